"""The Chamfer-distance matrix D of Sec. IV-B over subsampled clouds, cached on disk.

d_CD(X, Y) = SCD(X, Y) + SCD(Y, X), SCD(X, Y) = mean_i min_j |x_i - y_j|: the authors' code's
definition (mean, not squared, distances), in which their delta thresholds are given (config.py
scales them to our normalisation). Each cloud is a random sample of `points` points (2048,
about the authors' 2000); its first `queries` points (128, a random subset) are the queries
of SCD. Sampling the queries adds noise (std about 0.002 against D's spread of 0.05-0.15) but
no bias, whereas thinning the clouds themselves would bias every distance upward. One
cKDTree per cloud answers the queries of all clouds at once: N trees, N^2 * queries lookups,
about 0.17 ms per pair on 2 cores (1,000 shapes: about 3 minutes, then cached).
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

log = logging.getLogger(__name__)

VERSION = "mean-l2-kdtree-v1"  # bump when the definition changes: it is part of the cache key


def scd_matrix(clouds_a: np.ndarray, clouds_b: np.ndarray, queries: int) -> np.ndarray:
    """S (A, B): SCD(a_i, b_j) from the first `queries` points of each a_i to all of b_j."""
    q = min(queries, clouds_a.shape[1])
    flat = np.ascontiguousarray(clouds_a[:, :q].reshape(-1, 3), np.float64)
    out = np.empty((len(clouds_a), len(clouds_b)))
    for j, cloud in enumerate(clouds_b):
        dist, _ = cKDTree(cloud).query(flat, workers=-1)
        out[:, j] = dist.reshape(len(clouds_a), q).mean(axis=1)
    return out


def chamfer_matrix(
    clouds_a: np.ndarray, clouds_b: np.ndarray | None = None, queries: int = 128
) -> np.ndarray:
    """D (A, B) float64 of d_CD between clouds_a (A, n, 3) and clouds_b (B, m, 3) (default a).

    For one set, D is symmetric with a zero diagonal.
    """
    a = np.asarray(clouds_a, np.float64)
    b = a if clouds_b is None else np.asarray(clouds_b, np.float64)
    if a.ndim != 3 or b.ndim != 3 or a.shape[2] != 3 or b.shape[2] != 3:
        raise ValueError(f"clouds must be (count, points, 3); got {a.shape} and {b.shape}")
    if clouds_b is None:
        s = scd_matrix(a, a, queries)
        out = s + s.T
        np.fill_diagonal(out, 0.0)
        return out
    return scd_matrix(a, b, queries) + scd_matrix(b, a, queries).T


def cache_key(queries: int, *arrays: np.ndarray) -> str:
    digest = hashlib.sha256(f"{VERSION} queries={queries}".encode())
    for arr in arrays:
        arr = np.ascontiguousarray(arr, np.float32)
        digest.update(str(arr.shape).encode())
        digest.update(arr.tobytes())
    return digest.hexdigest()[:20]


def cached_chamfer_matrix(
    cache_dir: str | Path,
    clouds_a: np.ndarray,
    clouds_b: np.ndarray | None = None,
    queries: int = 128,
) -> np.ndarray:
    """chamfer_matrix, stored as CACHE_DIR/chamfer-KEY.npy, KEY a hash of clouds and queries."""
    arrays = (clouds_a,) if clouds_b is None else (clouds_a, clouds_b)
    path = Path(cache_dir) / f"chamfer-{cache_key(queries, *arrays)}.npy"
    if path.is_file():
        log.info("Chamfer matrix from the cache %s", path)
        return np.load(path)
    shape = (len(clouds_a), len(arrays[-1]))
    log.info("computing the Chamfer matrix of %d x %d clouds", *shape)
    matrix = chamfer_matrix(clouds_a, clouds_b, queries)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npy")
    np.save(tmp, matrix)
    tmp.replace(path)
    return matrix
