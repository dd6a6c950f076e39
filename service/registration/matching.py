"""Putative correspondences from local features: the paper's nn_K (Eq. 10)."""

import numpy as np

from service.registration.kernels import matching as kernels

_MAX_ENTRIES = 16_000_000  # float32 distances held at once (64 MB)


def knn(query_feats: np.ndarray, base_feats: np.ndarray, k: int) -> np.ndarray:
    """Indices (N, k) of each query feature's k nearest base features (L2, exact), nearest first.
    (knn_with_distances without the distances.)"""
    return knn_with_distances(query_feats, base_feats, k)[0]


def knn_with_distances(query_feats: np.ndarray, base_feats: np.ndarray, k: int):
    """Indices (N, k) of each query feature's k nearest base features (L2, exact), nearest
    first (ties to the lower index), and their squared distances less |query feature|^2
    (N, k), which order them.

    Why not FAISS's flat index: at the sizes of one registration (about 1,000 x 1,000 features)
    its selection, not its distances, is the cost (about 7 ms, of which the matrix product is
    1). Here the distances are one matrix product, |q - b|^2 = |q|^2 - 2 q.b + |b|^2 with
    |q|^2 left out (the same along a row), and the k nearest one compiled pass over each row
    (kernels.k_smallest_distances).
    """
    n, m = len(query_feats), len(base_feats)
    k = min(k, m)
    if n == 0 or k == 0:
        return np.zeros((n, k), np.int64), np.zeros((n, k), np.float32)
    q = np.asarray(query_feats, np.float32)
    b = np.ascontiguousarray(base_feats, np.float32)
    base_sq = np.ascontiguousarray((b * b).sum(axis=1))
    # Rows in chunks, so that a huge query never holds more than about 64 MB of distances.
    chunk = max(1, _MAX_ENTRIES // m)
    parts = [
        kernels.k_smallest_distances(np.ascontiguousarray(q[i : i + chunk] @ b.T), base_sq, k)
        for i in range(0, n, chunk)
    ]
    if len(parts) == 1:
        return parts[0]
    return tuple(np.concatenate(x) for x in zip(*parts, strict=True))


def merge_nearest(indices: list[np.ndarray], distances: list[np.ndarray], k: int) -> np.ndarray:
    """The k nearest (N, k) of each row among several knn_with_distances answers over disjoint
    parts of one base (indices into the whole base), nearest first: the k nearest of the whole
    base when the parts cover it, since each of them is among its own part's k nearest."""
    idx, dist = np.concatenate(indices, axis=1), np.concatenate(distances, axis=1)
    order = np.argsort(dist, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(idx, order, axis=1)


def nn_k_pairs(
    query_feats: np.ndarray,
    cad_feats: np.ndarray,
    k: int,
    query_subset: np.ndarray | None = None,
    cad_subset: np.ndarray | None = None,
) -> np.ndarray:
    """nn_K(F^X, F^Y): pairs (i, j) with j among the k nearest CAD features of query point i.

    query_feats (N, C), cad_feats (M, C). Optional index subsets restrict both sides (the
    symmetry-constrained matching of one part to another). Returns (P, 2) int64 of
    (query index, cad index) into the full arrays; P = len(query side) * min(k, len(cad side)).
    """
    q_idx = np.arange(len(query_feats)) if query_subset is None else query_subset
    c_idx = np.arange(len(cad_feats)) if cad_subset is None else cad_subset
    if len(q_idx) == 0 or len(c_idx) == 0:
        return np.zeros((0, 2), np.int64)
    nearest = knn(query_feats[q_idx], cad_feats[c_idx], k)
    return pairs_of(q_idx, c_idx[nearest]).astype(np.int64)


def pairs_of(rows: np.ndarray, nearest: np.ndarray) -> np.ndarray:
    """(query index, CAD index) pairs (P, 2) of query rows (R,) and their nearest CAD indices
    (R, k), row by row."""
    return np.stack([np.repeat(rows, nearest.shape[1]), nearest.ravel()], axis=1)
