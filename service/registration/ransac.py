"""A vectorised, seeded RANSAC over 3-point correspondence samples, in numpy.

Why our own: Open3D's correspondence RANSAC is multi-threaded and gives different answers from
run to run; this one is bit-identical for a seed whatever the thread count, and batched so that
numpy does the inner loops. Hypotheses are pruned with Open3D's edge-length check, pre-scored on a
fixed subset of correspondences, and only the most promising are scored on all of them.
"""

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from service.registration.geometry import kabsch, transform


@dataclass(frozen=True)
class RansacParams:
    distance: float  # inlier threshold on |R src + p - dst|, in input units
    max_iterations: int = 20_000
    confidence: float = 0.999
    edge_similarity: float = 0.9  # each edge of a sampled triangle agrees to this ratio
    batch: int = 1_000
    prescore_size: int = 256  # correspondences used to rank hypotheses cheaply
    rescore_per_batch: int = 8  # hypotheses per batch scored on all correspondences
    refine_rounds: int = 3


@dataclass(frozen=True)
class RansacResult:
    """Best hypothesis: ``dst ≈ rotation @ src + translation`` on the inlier correspondences."""

    found: bool
    rotation: np.ndarray  # (3, 3); meaningful only when found
    translation: np.ndarray  # (3,)
    inliers: np.ndarray  # (M,) bool
    iterations: int
    timed_out: bool = False  # stopped at the deadline, before the confidence or iteration cap

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / max(len(self.inliers), 1)


def _valid_samples(src_tri: np.ndarray, dst_tri: np.ndarray, idx: np.ndarray, p: RansacParams):
    """Mask of samples with distinct indices, similar edge lengths and a non-degenerate triangle."""
    distinct = (idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])
    a, b = [0, 0, 1], [1, 2, 2]
    src_edges = np.linalg.norm(src_tri[:, a] - src_tri[:, b], axis=-1)
    dst_edges = np.linalg.norm(dst_tri[:, a] - dst_tri[:, b], axis=-1)
    similar = np.minimum(src_edges, dst_edges) >= p.edge_similarity * np.maximum(
        src_edges, dst_edges
    )
    area = np.linalg.norm(
        np.cross(src_tri[:, 1] - src_tri[:, 0], src_tri[:, 2] - src_tri[:, 0]), axis=-1
    )
    return distinct & similar.all(axis=1) & (area > 0.01 * p.distance**2)


def _count_inliers(src, dst, rot, trans, threshold_sq):
    """Inlier counts (H,) of H hypotheses rot (H, 3, 3), trans (H, 3) on src/dst (S, 3)."""
    residual = np.matmul(rot, src.T) + (trans[:, :, None] - dst.T[None])  # (H, 3, S)
    return ((residual * residual).sum(axis=1) < threshold_sq).sum(axis=1)


def _iterations_needed(inlier_ratio: float, confidence: float) -> float:
    """Samples needed to draw one all-inlier triple with the given confidence."""
    w3 = inlier_ratio**3
    if w3 <= 0.0:
        return np.inf
    if w3 >= 1.0:
        return 1.0
    return np.log(1.0 - confidence) / np.log(1.0 - w3)


def _inlier_mask(src, dst, rot, trans, threshold_sq):
    residual = transform(src, rot, trans) - dst
    return np.einsum("si,si->s", residual, residual) < threshold_sq


Fit = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def ransac(
    src: np.ndarray,
    dst: np.ndarray,
    params: RansacParams,
    rng: np.random.Generator,
    fit: Fit = kabsch,
    deadline: float | None = None,
) -> RansacResult:
    """Robust rigid fit ``dst ≈ R @ src + p`` from putative correspondences src[i] <-> dst[i].

    src, dst: (M, 3) float, M >= 3. `fit` solves batches of samples (kabsch, or a constrained
    fit such as yaw-only). `deadline` (a time.perf_counter() value) stops sampling early.
    Deterministic for a given rng state, unless the deadline cuts it short.
    """
    if len(src) != len(dst) or len(src) < 3:
        raise ValueError(f"RANSAC needs >= 3 paired points; got {len(src)} and {len(dst)}")
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    m, thr_sq = len(src), params.distance**2
    # Hypotheses are fitted in float64 but counted in float32: counting is the inner loop.
    src32, dst32 = src.astype(np.float32), dst.astype(np.float32)
    subset = rng.choice(m, size=min(m, params.prescore_size), replace=False)
    best = (-1, np.eye(3), np.zeros(3))
    done, needed, timed_out = 0, float(params.max_iterations), False
    while done < min(needed, params.max_iterations):
        if deadline is not None and done > 0 and time.perf_counter() > deadline:
            timed_out = True
            break
        n = min(params.batch, params.max_iterations - done)
        idx = rng.integers(0, m, size=(n, 3))
        done += n
        ok = _valid_samples(src[idx], dst[idx], idx, params)
        if not ok.any():
            continue
        rot, trans = fit(src[idx[ok]], dst[idx[ok]])
        rot32, trans32 = rot.astype(np.float32), trans.astype(np.float32)
        pre = _count_inliers(src32[subset], dst32[subset], rot32, trans32, thr_sq)
        top = np.argsort(-pre, kind="stable")[: params.rescore_per_batch]
        full = _count_inliers(src32, dst32, rot32[top], trans32[top], thr_sq)
        k = int(np.argmax(full))
        if full[k] > best[0]:
            best = (int(full[k]), rot[top[k]], trans[top[k]])
            needed = _iterations_needed(best[0] / m, params.confidence)
    if best[0] < 3:
        return RansacResult(False, np.eye(3), np.zeros(3), np.zeros(m, bool), done, timed_out)
    rot, trans, inliers = _refine(src, dst, best[1], best[2], thr_sq, params.refine_rounds, fit)
    return RansacResult(True, rot, trans, inliers, done, timed_out)


def _refine(src, dst, rot, trans, thr_sq, rounds, fit):
    """Re-fit on all inliers while that does not lose inliers (the usual RANSAC polish)."""
    inliers = _inlier_mask(src, dst, rot, trans, thr_sq)
    for _ in range(rounds):
        new_rot, new_trans = fit(src[inliers], dst[inliers])
        new_inliers = _inlier_mask(src, dst, new_rot, new_trans, thr_sq)
        if new_inliers.sum() < inliers.sum():
            break
        rot, trans, inliers = new_rot, new_trans, new_inliers
    return rot, trans, inliers
