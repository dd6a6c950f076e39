"""The aligned Chamfer distance of a whole shortlist at once (rerank.py): every model's alignment
poses in a few batched numpy calls, the query's field filled by a compiled pass, and one
compiled call (kernels.aligned_chamfers) for every model's two terms.

The same distances, to the bit, as rerank.aligned_chamfer model by model with
geometry.principal_axes_poses / yaw_poses and a DistanceField of the query
(tests/service/retrieval/test_aligned.py): each product here is numpy's on the same operands,
batched over the models, and each kernel keeps the order of the sums it replaced.
"""

from collections.abc import Sequence

import numpy as np

from service.geometry.distance import DistanceField
from service.geometry.kernels import HALF_TO_FLOAT
from service.geometry.rigid import _AXIS_MAPS, _FLIP_LAST, yaw_poses
from service.retrieval import kernels


class QueryField(DistanceField):
    """A DistanceField of the query's points, the same grid to the bit, filled by visiting
    each point's neighbourhood of nodes (kernels.nearest_within) instead of a KD-tree search
    from each node near the points: a query's field is built per request."""

    def __init__(self, xyz: np.ndarray, cell: float, truncate: float):
        if cell <= 0 or truncate <= 0:
            raise ValueError(f"cell and truncate must be positive; got {cell}, {truncate}")
        # The grid of DistanceField.__init__, by the same expressions.
        self.cell, self.truncate = float(cell), float(truncate)
        self.origin = xyz.min(axis=0) - truncate
        shape = np.ceil((xyz.max(axis=0) + truncate - self.origin) / cell).astype(int) + 1
        axes = [self.origin[i] + cell * np.arange(shape[i]) for i in range(3)]
        dist = kernels.nearest_within(
            np.ascontiguousarray(xyz, np.float64),
            *(np.ascontiguousarray(a, np.float64) for a in axes),
            float(cell), float(truncate),
        )  # fmt: skip
        self.grid = np.minimum(dist, truncate).astype(np.float16)
        self._bits, self._origin = self.grid.view(np.uint16), self.origin.astype(np.float64)


def shortlist_poses(query_xyz, query_frame, cad_frames: Sequence, up, yaws: int):
    """Every model's alignment poses to the query, rot (M, H, 3, 3) and trans (M, H, 3):
    principal_axes_poses of each (cad_frames: their principal_frame), or with `up` its
    yaw_poses; the same products on the same operands, batched over the models."""
    q_centre, q_axes = query_frame
    centres = [centre for centre, _ in cad_frames]
    if up is not None:
        # The yaws do not depend on the model, only the translation mapping its centroid.
        rots, _ = yaw_poses(query_xyz, centres[0][None], up, yaws)
        trans = np.stack([q_centre - rots @ c for c in centres])
        return np.ascontiguousarray(np.broadcast_to(rots, (len(centres), *rots.shape))), trans
    # Each (3, 3) as principal_frame gives it (a view, reversed columns), so that every product
    # sees the operands, strides included, that principal_axes_poses gives it.
    eigvecs = np.stack([axes[:, ::-1] for _, axes in cad_frames])
    cad_axes_t = np.transpose(eigvecs[:, :, ::-1], (0, 2, 1))[:, None]
    rots = np.matmul(q_axes @ _AXIS_MAPS, cad_axes_t)
    flip = np.linalg.det(rots) < 0
    flipped = np.matmul(q_axes @ _FLIP_LAST @ _AXIS_MAPS, cad_axes_t)
    rots = np.where(flip[..., None, None], flipped, rots)
    trans = np.stack([q_centre - rots[m] @ c for m, c in enumerate(centres)])
    return rots, trans


def aligned_chamfers(
    query_sub: np.ndarray,
    query_field: DistanceField,
    cad_subs: Sequence[np.ndarray],
    cad_fields: Sequence[DistanceField],
    rot: np.ndarray,
    trans: np.ndarray,
    backward_poses: int,
) -> np.ndarray:
    """rerank.aligned_chamfer of every model (M,), in one compiled call: model m's subsample
    cad_subs[m] and field cad_fields[m], its poses rot[m] (H, 3, 3), trans[m] (H, 3)."""
    sizes = np.array([f._bits.size for f in cad_fields], np.int64)
    dims = np.empty((len(cad_fields), 4), np.int64)
    dims[:, 0] = np.cumsum(sizes) - sizes
    dims[:, 1:] = [f._bits.shape for f in cad_fields]
    starts = np.zeros(len(cad_subs) + 1, np.int64)
    starts[1:] = np.cumsum([len(s) for s in cad_subs])
    return kernels.aligned_chamfers(
        np.concatenate([f._bits.ravel() for f in cad_fields]), dims,
        np.stack([f._origin for f in cad_fields]),
        np.array([1.0 / f.cell for f in cad_fields]), np.array([f.truncate for f in cad_fields]),
        np.ascontiguousarray(query_sub, np.float64), np.ascontiguousarray(rot, np.float64),
        np.ascontiguousarray(trans, np.float64),
        np.ascontiguousarray(np.concatenate(cad_subs), np.float64), starts,
        query_field._bits.ravel(), np.array(query_field._bits.shape, np.int64),
        query_field._origin, 1.0 / query_field.cell, query_field.truncate,
        backward_poses, HALF_TO_FLOAT,
    )  # fmt: skip
