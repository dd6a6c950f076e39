"""Cheap validation on held-out shapes: local feature matching and global retrieval.

The pairs follow the deployed protocol (and service/eval's split): each held-out shape Y is a
query, its partner P a random one of its 10% most similar database shapes (Chamfer D, the
database = the real training shapes), both under random SO(3) poses and translations.

- inlier ratio of a pair: among Y's voxels that have a voxel of P within `match_radius` in NCC,
  the fraction whose nearest neighbour in feature space lies within `match_radius` in NCC;
  feature-match recall (FMR, as FCGF) = the fraction of pairs whose inlier ratio >= 5%.
- the same-instance inlier ratio: Y against another sample of the same held-out shape under
  another pose (FCGF's setting, a diagnostic: rotation invariance without shape variation).
- Precision@M: the posed queries' global features against the canonical database's, M = 10%
  of the database, relevant = the query's M nearest database shapes by Chamfer distance.
Any extractor can be scored on the same pairs (FPFH: ClassicalExtractor) with `evaluate`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from model.encoder.resunet import ResUNet
from model.train.chamfer import cached_chamfer_matrix
from model.train.data import TrainShape, View, fixed_samples
from service.features.invariants import input_features
from service.features.kernel_maps import build_kernel_maps, voxelise
from service.geometry.rigid import random_rotation

# xyz (N, 3) -> (points (M, 3), local (M, C), global (D,)): row i of local belongs to points[i]
Extract = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class ValidationSet:
    pairs: tuple[tuple[View, View], ...]  # (query Y: held-out shape, partner P: database shape)
    same: tuple[View, ...]  # another posed sample of each query's own shape
    database: tuple[np.ndarray, ...]  # canonical NCC clouds
    relevant: tuple[frozenset, ...]  # per query: its M nearest database shapes by Chamfer
    m: int


def _posed(shape: TrainShape, index: int, points: int, rng: np.random.Generator) -> View:
    ncc = shape.sample(points, rng)
    rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, size=3)
    return View((ncc @ rot.T + trans).astype(np.float32), ncc, rot, trans, index)


def build_validation(
    queries: list[TrainShape],
    database: list[TrainShape],
    *,
    points: int,
    chamfer_points: int,
    chamfer_queries: int,
    top_fraction: float,
    seed: int,
    cache_dir: str | Path,
) -> ValidationSet:
    """The fixed validation pairs and retrieval queries; the same for every call with a seed."""
    dist = cached_chamfer_matrix(
        cache_dir,
        fixed_samples(queries, chamfer_points, seed),
        fixed_samples(database, chamfer_points, seed + 1),
        chamfer_queries,
    )
    m = max(1, round(top_fraction * len(database)))
    rng = np.random.default_rng(seed)
    pairs, relevant = [], []
    for q, shape in enumerate(queries):
        nearest = np.argsort(dist[q], kind="stable")[:m]
        partner = int(rng.choice(nearest))
        y = _posed(shape, q, points, rng)
        pairs.append((y, _posed(database[partner], partner, points, rng)))
        relevant.append(frozenset(int(i) for i in nearest))
    db = tuple(s.sample(points, np.random.default_rng([seed, i])) for i, s in enumerate(database))
    same_rng = np.random.default_rng([seed, 2])  # its own stream: the pairs above do not change
    same = tuple(_posed(s, q, points, same_rng) for q, s in enumerate(queries))
    return ValidationSet(tuple(pairs), same, db, tuple(relevant), m)


def torch_extractor(model: ResUNet, voxel_size: float, input_kind: str = "ones") -> Extract:
    """The served path (voxelise, maps, one cloud) with the torch model in eval mode."""

    def extract(xyz: np.ndarray):
        voxels = voxelise(xyz, voxel_size)
        maps = build_kernel_maps(voxels.coords)
        feats = torch.from_numpy(input_features(input_kind, voxels.means, voxel_size))
        with torch.no_grad():
            local, global_ = model(feats, {k: torch.from_numpy(v) for k, v in maps.maps.items()})
        return voxels.means, local.numpy(), global_[0].numpy()

    return extract


def inlier_ratio(ncc_y, f_y, ncc_p, f_p, radius: float) -> float:
    """Of Y's points with a P point within radius (NCC), those whose feature match is too."""
    near, _ = cKDTree(ncc_p).query(ncc_y, distance_upper_bound=radius)
    matchable = near < radius
    if not matchable.any():
        return 0.0
    _, nn = cKDTree(f_p).query(f_y[matchable])
    return float(np.mean(np.linalg.norm(ncc_y[matchable] - ncc_p[nn], axis=1) < radius))


def _to_ncc(points: np.ndarray, view: View) -> np.ndarray:
    return (points - view.trans) @ view.rot  # R^T (x - p), row-wise


def evaluate(extract: Extract, vs: ValidationSet, radius: float, min_ratio: float) -> dict:
    """Local (inlier ratio, FMR) and global (Precision@M) metrics of an extractor on vs."""
    ratios, same, query_globals = [], [], []
    for (y, p), y2 in zip(vs.pairs, vs.same, strict=True):
        (pts_y, f_y, g_y), (pts_p, f_p, _) = extract(y.xyz), extract(p.xyz)
        ratios.append(inlier_ratio(_to_ncc(pts_y, y), f_y, _to_ncc(pts_p, p), f_p, radius))
        pts_2, f_2, _ = extract(y2.xyz)
        same.append(inlier_ratio(_to_ncc(pts_y, y), f_y, _to_ncc(pts_2, y2), f_2, radius))
        query_globals.append(g_y)
    db = np.stack([extract(x)[2] for x in vs.database])
    hits = []
    for g, rel in zip(query_globals, vs.relevant, strict=True):
        top = np.argsort(np.linalg.norm(db - g, axis=1), kind="stable")[: vs.m]
        hits.append(len(rel & {int(i) for i in top}) / vs.m)
    return {
        "pairs": len(ratios),
        "inlier_ratio": float(np.mean(ratios)),
        "feature_match_recall": float(np.mean(np.array(ratios) >= min_ratio)),
        "inlier_ratio_same": float(np.mean(same)),
        "feature_match_recall_same": float(np.mean(np.array(same) >= min_ratio)),
        "precision_at_m": float(np.mean(hits)),
        "m": vs.m,
        "random_precision": vs.m / len(vs.database),
    }


def fpfh_extractor(voxel_size: float) -> Extract:
    """FPFH + the D2-style shape descriptor of the classical backend, as an Extract."""
    from service.features.classical import ClassicalExtractor

    classical = ClassicalExtractor(voxel_size)

    def extract(xyz: np.ndarray):
        f = classical.extract(xyz)
        return f.xyz, f.local, f.global_

    return extract
