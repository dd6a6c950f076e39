"""Re-ranking retrieval by the shapes themselves: the aligned Chamfer distance.

The global descriptor shortlists: it is a few dozen numbers per model and scales to millions of
models in FAISS, but it cannot tell apart shapes that differ only in where their parts are. The
ground truth of retrieval is the Chamfer distance between shapes in the category's canonical
pose (paper Sec. IV-B), which needs the query in that pose. So each of the descriptor's `pool`
nearest models is aligned to the query by the 24 principal-axes poses (the poses that map its
principal axes and centroid onto the query's; `geometry.principal_axes_poses`), or, when the
caller gives the gravity direction `up`, by UP_YAWS upright yaws about it (`geometry.yaw_poses`),
and scored by the lowest truncated Chamfer distance over them:

    chamfer = min over poses of  SCD(query -> posed model) + SCD(posed model -> query)

the first term looked up in the model's distance field (the one registration verifies with,
cached per model), the second in a coarser field of the query, built once per request. Both are
means over a fixed subsample. The final order fuses the two signals, each divided by its median
over the pool so that neither needs units:

    score = chamfer / median(chamfer) + descriptor_weight * distance / median(distance)

A partial view makes the model -> query term large for every model alike (the model's hidden
side has no query point near it; truncation bounds it), and the descriptor term keeps its vote.
Measured on leave-one-out over the eval database: docs/evaluation.md, "Re-ranking retrieval".

`aligned_chamfer` scores one model; `ShapeReranker.rerank` scores the whole shortlist in one
compiled call (aligned.py), with the same values to the bit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from service.features.base import Features
from service.geometry.distance import DistanceField
from service.geometry.rigid import principal_axes_poses, principal_frame, yaw_poses
from service.model_cache import ModelCache
from service.retrieval.aligned import QueryField, aligned_chamfers, shortlist_poses
from service.retrieval.scale_search import best_scale

QUERY_CELL = 2.0  # the query's field step, in model-field cells: built per request, so coarse
# At most this many nodes in the query's field (aligned.QueryField); a query far larger than the
# category's models (wrong units) gets a coarser field instead of an unbounded one.
QUERY_FIELD_NODES = 100_000
BACKWARD_POSES = 6  # of the poses, those that get the model -> query term too
UP_YAWS = 36  # with `up`: upright yaws 10 degrees apart


@dataclass(frozen=True)
class RerankParams:
    pool: int = 20  # descriptor neighbours that get aligned; 0 turns re-ranking off
    points: int = 256  # subsample of each side in the two Chamfer terms
    descriptor_weight: float = 0.5  # weight of the (median-normalised) descriptor distance


def spread_subsample(xyz: np.ndarray, n: int) -> np.ndarray:
    """n rows of xyz at even strides: deterministic, and spread over the shape, because voxel
    means come in sorted-key order (x slowest)."""
    if len(xyz) <= n:
        return xyz
    return xyz[np.linspace(0, len(xyz) - 1, n).astype(np.int64)]


def aligned_chamfer(
    query_sub: np.ndarray,
    query_field: DistanceField,
    cad_sub: np.ndarray,
    cad_field: DistanceField,
    rot: np.ndarray,
    trans: np.ndarray,
) -> float:
    """The lowest truncated bidirectional Chamfer distance over the poses ``query ≈ rot @ cad +
    trans``, each term a mean over a subsample of its side (`spread_subsample`); the model ->
    query term only for the BACKWARD_POSES best by the query -> model term."""
    forward = cad_field.mean_distance(query_sub, rot, trans)
    # The model -> query term only for the poses that the query -> model term ranks best: a
    # pose that puts the query far from the model is not the minimum anyway.
    best = np.argsort(forward, kind="stable")[:BACKWARD_POSES]
    rot, trans, forward = rot[best], trans[best], forward[best]
    # The model's points in the query frame: x = R m + p, i.e. the inverse pose R^T, -R^T p.
    inv_rot = np.transpose(rot, (0, 2, 1))
    inv_trans = -np.einsum("hij,hj->hi", inv_rot, trans)
    backward = query_field.mean_distance(cad_sub, inv_rot, inv_trans)
    return float((forward + backward).min())


class ShapeReranker:
    """Orders a descriptor shortlist by aligned Chamfer distance fused with the descriptor."""

    def __init__(self, params: RerankParams, field_of: Callable[[Features], DistanceField]):
        if params.points < 8 or params.descriptor_weight < 0:
            raise ValueError("re-ranking needs points >= 8 and a non-negative descriptor_weight")
        self.params = params
        self._field_of = field_of  # the model's distance field (the engine's cache)
        self._models = ModelCache()  # each model's principal frame and subsample

    @property
    def enabled(self) -> bool:
        return self.params.pool > 0

    def rerank(
        self, query: Features, models: Sequence[Features], distances, up=None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The order of `models`, best first, and each one's aligned Chamfer distance (the
        query's units). distances: each model's descriptor distance to the query; up: the
        gravity-up unit vector in the query frame, or None."""
        fields = [self._field_of(m) for m in models]
        if not fields:
            return np.arange(0), np.zeros(0)
        query_field, frame, query_sub = self._query_side(query, fields[0])
        # aligned_chamfer of every model, in one compiled call (aligned.py; the same values).
        cad_frames, cad_subs = zip(*(self._model(m) for m in models), strict=True)
        rot, trans = shortlist_poses(query.xyz, frame, cad_frames, up, UP_YAWS)
        chamfer = aligned_chamfers(
            query_sub, query_field, cad_subs, fields, rot, trans, BACKWARD_POSES
        )
        return self._fused(chamfer, distances), chamfer

    def rerank_scaled(
        self, query: Features, models: Sequence[Features], distances, scales, up=None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """rerank with each model's size in the query searched too (scale_search.py): the
        order, each model's aligned Chamfer distance at its best scale (query units) and that
        scale s (``query ≈ s R model + p``), for the scales (T,) a geometric grid."""
        fields = [self._field_of(m) for m in models]
        if not fields:
            return np.arange(0), np.zeros(0), np.zeros(0)
        query_field, frame, query_sub = self._query_side(query, fields[0])
        chamfer, best = np.zeros(len(models)), np.ones(len(models))
        for i, (model, field) in enumerate(zip(models, fields, strict=True)):
            cad_sub, poses = self._poses(query, model, frame, up)
            rot, trans = poses
            best[i], chamfer[i] = best_scale(
                query_sub, query_field, cad_sub, field, rot, trans, frame[0], scales,
                backward_poses=BACKWARD_POSES,
            )  # fmt: skip
        return self._fused(chamfer, distances), chamfer, best

    def _query_side(self, query: Features, model_field: DistanceField):
        """The query's field, principal frame and subsample, once for all models; the field's
        step and truncation follow the models' fields (the engine's), so the two terms are on
        one scale."""
        cell, truncate = model_field.cell, model_field.truncate
        volume = np.prod(np.ptp(query.xyz, axis=0) + 2 * truncate)
        cell = max(QUERY_CELL * cell, float(np.cbrt(volume / QUERY_FIELD_NODES)))
        query_field = QueryField(query.xyz, cell, truncate)
        query_sub = spread_subsample(query.xyz, self.params.points)
        return query_field, principal_frame(query.xyz), query_sub

    def _poses(self, query: Features, model: Features, frame, up):
        """The model's subsample and its alignment poses to the query (R (H, 3, 3), p (H, 3))."""
        cad_frame, cad_sub = self._model(model)
        if up is None:
            return cad_sub, principal_axes_poses(query.xyz, model.xyz, frame, cad_frame)
        return cad_sub, yaw_poses(query.xyz, model.xyz, up, UP_YAWS)

    def _fused(self, chamfer: np.ndarray, distances) -> np.ndarray:
        """The order, best first, of the Chamfer distances fused with the descriptor's."""
        weight = self.params.descriptor_weight
        score = _over_median(chamfer) + weight * _over_median(np.asarray(distances, np.float64))
        return np.argsort(score, kind="stable")

    def _model(self, model: Features):
        """The model's principal frame and subsample, computed once (keyed like the engine's
        caches by its feature array, which the value does not hold)."""
        points = self.params.points
        return self._models.get(
            model.local,
            points,
            lambda: (principal_frame(model.xyz), spread_subsample(model.xyz, points)),
        )


def _over_median(values: np.ndarray) -> np.ndarray:
    """values / their median (unchanged when the median is 0: all equal, or one value)."""
    median = float(np.median(values))
    return values / median if median > 0 else values
