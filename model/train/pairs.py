"""Which shapes and which points are positives and negatives (Sec. IV-B, then IV-A).

Global: P_G(Y_i) = {Y_j : Rank_i(Y_j) <= tau+ |Y|, D_ij <= delta+} and
N_G(Y_i) = {Y_j : Rank_i(Y_j) >= tau- |Y|, D_ij >= delta-}, Rank 1 = the nearest other shape.
Local: positive point pairs between Y and P are those within tau in NCC (Eq. 1 on Eq. 3's
coordinates); negative pairs are random pairs at least `min_distance` apart in NCC, between Y
and P (the complement of the positives, with a margin) and between Y and N. A negative must
also be that far from every symmetric image S a of its anchor (S in the anchor shape's
symmetry maps, data.symmetry_maps): the two legs of a mirror-symmetric chair, or the four of a
square table, look the same to a rotation-invariant feature, and matching resolves them with
symmetry (Sec. IV-C). Asking the features to tell them apart would be a contradiction, and
hardest-negative mining would find exactly those points.
All point indices are rows of the clouds given (voxels, in training).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class GlobalSets:
    """positives[i], negatives[i]: int64 indices of P_G(Y_i) and N_G(Y_i), nearest first."""

    positives: tuple[np.ndarray, ...]
    negatives: tuple[np.ndarray, ...]

    @property
    def anchors(self) -> np.ndarray:
        """The shapes with a non-empty P_G and N_G: the ones that can anchor a triplet."""
        pairs = zip(self.positives, self.negatives, strict=True)
        ok = [len(p) > 0 and len(n) > 0 for p, n in pairs]
        return np.flatnonzero(ok)


def global_sets(
    dist: np.ndarray, tau_pos: float, tau_neg: float, delta_pos: float, delta_neg: float
) -> GlobalSets:
    """P_G and N_G of every shape from the Chamfer matrix dist (N, N)."""
    n = len(dist)
    top = max(1, int(tau_pos * n))  # ranks 1..top
    first_neg = max(1, math.ceil(tau_neg * n)) - 1  # rank >= tau- n, as an index into `order`
    positives, negatives = [], []
    for i in range(n):
        order = np.argsort(dist[i], kind="stable")
        order = order[order != i]
        pos, neg = order[:top], order[first_neg:]
        positives.append(pos[dist[i, pos] <= delta_pos])
        negatives.append(neg[dist[i, neg] >= delta_neg])
    return GlobalSets(tuple(positives), tuple(negatives))


def positive_pairs(
    ncc_a: np.ndarray, ncc_b: np.ndarray, radius: float, max_pairs: int, rng: np.random.Generator
) -> np.ndarray:
    """(K, 2) int64 pairs (i, j) with |a_i - b_j| < radius, at most max_pairs, drawn at random."""
    tree_a, tree_b = cKDTree(ncc_a), cKDTree(ncc_b)
    found = tree_a.sparse_distance_matrix(tree_b, radius, output_type="ndarray")
    pairs = np.stack([found["i"], found["j"]], axis=1).astype(np.int64)
    pairs = pairs[found["v"] < radius]
    if len(pairs) > max_pairs:
        pairs = pairs[rng.choice(len(pairs), max_pairs, replace=False)]
    return pairs


def negative_pairs(
    ncc_a: np.ndarray,
    ncc_b: np.ndarray,
    count: int,
    min_distance: float,
    rng: np.random.Generator,
    symmetries: tuple[np.ndarray, ...] = (),
) -> np.ndarray:
    """(K <= count, 2) int64 random pairs (i, j) with |S a_i - b_j| >= min_distance for S = I
    and every symmetry map S of a's shape."""
    i = rng.integers(len(ncc_a), size=2 * count)
    j = rng.integers(len(ncc_b), size=2 * count)
    far = np.ones(len(i), bool)
    for s in (np.eye(3), *symmetries):
        far &= np.linalg.norm(ncc_a[i] @ s.T - ncc_b[j], axis=1) >= min_distance
    return np.stack([i[far], j[far]], axis=1)[:count].astype(np.int64)


def far_mask(
    ncc_anchor: np.ndarray,
    ncc_cand: np.ndarray,
    min_distance: float,
    symmetries: tuple[np.ndarray, ...] = (),
) -> np.ndarray:
    """(A, K) bool: candidate k is at least min_distance in NCC from anchor a and from each
    of its symmetric images (a negative)."""
    allowed = np.ones((len(ncc_anchor), len(ncc_cand)), bool)
    for s in (np.eye(3), *symmetries):
        diff = (ncc_anchor @ s.T)[:, None, :] - ncc_cand[None, :, :]
        allowed &= (diff**2).sum(-1) >= min_distance**2
    return allowed


def matched_fraction(ncc_a: np.ndarray, ncc_b: np.ndarray, radius: float) -> float:
    """The fraction of a's points with a point of b within radius."""
    dist, _ = cKDTree(ncc_b).query(ncc_a, distance_upper_bound=radius)
    return float(np.mean(dist < radius))
