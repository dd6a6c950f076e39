"""Putative correspondences from local features: the paper's nn_K (Eq. 10)."""

import numpy as np

# Columns per block in knn's two-stage selection (see knn).
_BLOCK = 8
_MAX_BLOCK_ENTRIES = 16_000_000  # float32 distances held at once (64 MB)


def knn(query_feats: np.ndarray, base_feats: np.ndarray, k: int) -> np.ndarray:
    """Indices (N, k) of each query feature's k nearest base features (L2, exact), nearest first.
    (knn_with_distances without the distances.)"""
    return knn_with_distances(query_feats, base_feats, k)[0]


def knn_with_distances(query_feats: np.ndarray, base_feats: np.ndarray, k: int):
    """Indices (N, k) of each query feature's k nearest base features (L2, exact), nearest
    first, and their squared distances less |query feature|^2 (N, k), which order them.

    Why not FAISS's flat index: at the sizes of one registration (about 1,000 x 1,000 features)
    its selection, not its distances, is the cost (about 7 ms, of which the matrix product is 1),
    and so is numpy's argpartition, row by row. Here the distances are one matrix product, and
    the k nearest are found in two stages of k vectorised argmins: first the k of _BLOCK blocks
    of columns whose nearest member is nearest, then the k nearest of those blocks' columns.
    Exact: each of a row's k nearest is the nearest of its own block, or shares its block with a
    nearer one, so no block outside the k first holds one of them.
    """
    n, m = len(query_feats), len(base_feats)
    k = min(k, m)
    if n == 0 or k == 0:
        return np.zeros((n, k), np.int64), np.zeros((n, k), np.float32)
    q = np.asarray(query_feats, np.float32)
    b = np.asarray(base_feats, np.float32)
    # Rows in blocks, so that a huge query never holds more than about 64 MB of distances.
    chunk = max(1, _MAX_BLOCK_ENTRIES // (_BLOCK * -(-m // _BLOCK)))
    if n > chunk:
        parts = [knn_with_distances(q[i : i + chunk], b, k) for i in range(0, n, chunk)]
        return tuple(np.concatenate(x) for x in zip(*parts, strict=True))
    # Block j holds the columns j, j + width, j + 2 width, ... (padded with infinitely far ones),
    # so that the blocks' minima are one reduction over the middle axis of a (N, _BLOCK, width)
    # view: numpy reduces a middle axis at full speed, a short last one slowly.
    width = -(-m // _BLOCK)
    padded = np.zeros((_BLOCK * width, b.shape[1]), np.float32)
    padded[:m] = b
    sq = np.full(_BLOCK * width, np.inf, np.float32)
    sq[:m] = (b * b).sum(axis=1)
    # |q - b|^2 = |q|^2 - 2 q.b + |b|^2, and |q|^2 is the same along a row.
    dist = q @ padded.T
    dist *= -2.0
    dist += sq
    if width <= k:  # too few columns for blocks to save anything
        return _k_smallest(dist[:, :m], np.arange(m), k)
    blocked = dist.reshape(n, _BLOCK, width)
    nearest_blocks, _ = _k_smallest(blocked.min(axis=1), np.arange(width), k)  # (N, k)
    rows = np.arange(n)[:, None]
    cand = blocked[rows, :, nearest_blocks].reshape(n, k * _BLOCK)  # (N, k, _BLOCK) flattened
    cols = (nearest_blocks[:, :, None] + width * np.arange(_BLOCK)).reshape(n, k * _BLOCK)
    return _k_smallest(cand, cols, k)


def _k_smallest(dist: np.ndarray, cols: np.ndarray, k: int):
    """Of each row of dist (n, c) the columns (from cols, (c,) or (n, c)) of the k smallest and
    their values (n, k), smallest first, by k argmins over the rows (k is small)."""
    dist = np.array(dist, np.float32)  # a copy: the chosen entries are struck out below
    cols = np.broadcast_to(cols, dist.shape)
    rows = np.arange(len(dist))
    out, values = np.empty((len(dist), k), np.int64), np.empty((len(dist), k), np.float32)
    for i in range(k):
        j = dist.argmin(axis=1)
        out[:, i], values[:, i] = cols[rows, j], dist[rows, j]
        dist[rows, j] = np.inf
    return out, values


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
