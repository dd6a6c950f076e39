"""Putative correspondences from local features: the paper's nn_K (Eq. 10)."""

import faiss
import numpy as np


def knn(query_feats: np.ndarray, base_feats: np.ndarray, k: int) -> np.ndarray:
    """Indices (N, k) of each query feature's k nearest base features (L2, exact)."""
    k = min(k, len(base_feats))
    index = faiss.IndexFlatL2(base_feats.shape[1])
    index.add(np.ascontiguousarray(base_feats, dtype=np.float32))
    _, idx = index.search(np.ascontiguousarray(query_feats, dtype=np.float32), k)
    return idx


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
    pairs = np.stack([np.repeat(q_idx, nearest.shape[1]), c_idx[nearest.ravel()]], axis=1)
    return pairs.astype(np.int64)
