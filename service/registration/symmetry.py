"""Symmetry-aided segmentation (the paper's Algorithm 1) and the part mappings it induces.

Rotation-invariant local features look alike on the mirror-image parts of a symmetric object. A
point's feature-space neighbours therefore sit on all G symmetric copies of it; G-means on their
3-D positions puts one centre on each copy, and the centres' decision boundaries (a Voronoi
partition of the whole cloud) approximate the symmetry planes. Over n random seeds the most even
split (smallest std of part sizes) wins.
"""

import itertools
from dataclasses import dataclass

import numpy as np

from service.registration.matching import knn


@dataclass(frozen=True)
class Segmentation:
    labels: np.ndarray  # (N,) part index in [0, G) of every point
    centres: np.ndarray  # (G, 3) the G-means centres whose Voronoi cells are the parts
    size_std: float  # std of the part sizes (the evenness the algorithm minimises)


def kmeans(points: np.ndarray, g: int, rng: np.random.Generator, iterations: int = 10):
    """Lloyd's k-means with k-means++ seeding on S point sets at once.

    points (S, K, 3) -> centres (S, g, 3). Every set is clustered independently; a fixed number
    of iterations (K is a handful of neighbours, so they converge in a few) keeps it batched.
    Deterministic per rng.
    """
    s, k, _ = points.shape
    rows = np.arange(s)
    centres = np.empty((s, g, 3))
    centres[:, 0] = points[rows, rng.integers(0, k, size=s)]
    for j in range(1, g):
        d2 = _sq_dist(points, centres[:, :j]).min(axis=2)  # (S, K)
        cdf = np.cumsum(d2, axis=1)
        total = cdf[:, -1:]
        # Inverse-CDF draw proportional to d2; sets with all points equal pick uniformly.
        u = rng.random((s, 1)) * np.where(total > 0, total, 1.0)
        pick = np.where(total[:, 0] > 0, (cdf < u).sum(axis=1), rng.integers(0, k, size=s))
        centres[:, j] = points[rows, np.minimum(pick, k - 1)]
    for _ in range(iterations):
        onehot = np.eye(g)[_sq_dist(points, centres).argmin(axis=2)]  # (S, K, g)
        counts = onehot.sum(axis=1)[..., None]  # (S, g, 1)
        sums = np.matmul(onehot.transpose(0, 2, 1), points)  # (S, g, 3)
        centres = np.where(counts > 0, sums / np.maximum(counts, 1), centres)  # empty: stay
    return centres


def _sq_dist(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Squared distances (S, N, G) between points (S, N, 3) and centres (S, G, 3), summed by
    axis (a fifth of the time of reducing a short last axis of an (S, N, G, 3) array)."""
    gap = points[:, :, None, 0] - centres[:, None, :, 0]
    total = gap * gap
    for a in (1, 2):
        gap = points[:, :, None, a] - centres[:, None, :, a]
        total += gap * gap
    return total


def assign(xyz: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Index of the nearest centre for every point (the decision boundaries of G-means):
    xyz (N, 3) and centres (G, 3) -> (N,); centres (S, G, 3) -> (S, N), one row per set.
    Ties go to the lower index."""
    batched = centres.ndim == 3
    c = centres if batched else centres[None]

    # One centre at a time on (S, N) arrays: an (S, N, G, 3) array of differences costs several
    # times more, in the segmentation of every query.
    def sq_dist(j: int) -> np.ndarray:  # (S, N) to centre j of every set
        d = [(xyz[None, :, a] - c[:, j, a, None]) ** 2 for a in range(3)]
        return d[0] + d[1] + d[2]

    best = sq_dist(0)
    labels = np.zeros(best.shape, np.int64)
    for j in range(1, c.shape[1]):
        d2 = sq_dist(j)
        closer = d2 < best
        labels[closer], best = j, np.where(closer, d2, best)
    return labels if batched else labels[0]


def segment(
    xyz: np.ndarray,
    feats: np.ndarray,
    g: int,
    n_seeds: int,
    neighbours: int,
    rng: np.random.Generator,
    min_separation: float = 0.5,
) -> Segmentation:
    """Algorithm 1: split xyz (N, 3) with features feats (N, C) into g near-symmetric parts.

    One addition to the paper: a seed whose feature-space neighbours all lie on one copy of the
    symmetric part gives G-means centres next to each other and an arbitrary (yet possibly even)
    split, so splits whose closest two centres are nearer than min_separation times the cloud's
    RMS radius are only used when no other split exists.
    """
    if g < 2 or len(xyz) < g:
        raise ValueError(
            f"segmentation needs g >= 2 and at least g points; got g={g}, N={len(xyz)}"
        )
    seeds = rng.choice(len(xyz), size=min(n_seeds, len(xyz)), replace=False)
    # nn_K(f_i, F^X) for every seed at once; the seed itself is its own first neighbour.
    neighbour_idx = knn(feats[seeds], feats, max(neighbours, g))
    # G-means on each seed's neighbours, and the whole cloud split by each set of centres.
    centres = kmeans(xyz[neighbour_idx].astype(np.float64), g, rng)  # (S, g, 3)
    labels = assign(xyz.astype(np.float64), centres)  # (S, N)
    rows = g * np.arange(len(labels))[:, None]
    sizes = np.bincount((labels + rows).ravel(), minlength=len(labels) * g)
    sizes = sizes.reshape(len(labels), g)  # (S, g)
    stds = sizes.std(axis=1)
    spread = float(np.sqrt(((xyz - xyz.mean(0)) ** 2).sum(1).mean()))
    pair_dist = np.linalg.norm(centres[:, :, None] - centres[:, None], axis=-1)
    closest = np.where(np.eye(g, dtype=bool), np.inf, pair_dist).min(axis=(1, 2))
    separated = closest >= min_separation * spread
    # The first of equally even splits, among those whose centres sit on distinct copies.
    pool = np.flatnonzero(separated) if separated.any() else np.arange(len(seeds))
    best = pool[np.argmin(stds[pool])]
    # Copies: a row of `labels` is a view that would keep all S rows alive in the model cache.
    return Segmentation(labels[best].copy(), centres[best].copy(), float(stds[best]))


def cyclic_order(centres: np.ndarray) -> np.ndarray:
    """Order of part centres (G, 3) by angle around their mean, in their best-fit plane."""
    rel = centres - centres.mean(0)
    _, _, vt = np.linalg.svd(rel)
    normal, ref = vt[2], rel[np.argmax(np.linalg.norm(rel, axis=1))]
    ref = ref / (np.linalg.norm(ref) + 1e-12)
    side = np.cross(normal, ref)
    return np.argsort(np.arctan2(rel @ side, rel @ ref), kind="stable")


def part_mappings(query_centres: np.ndarray, cad_centres: np.ndarray) -> list[np.ndarray]:
    """Candidate maps (as arrays m with query part i <-> CAD part m[i]) between two segmentations.

    G = 2: both maps. G >= 3: the parts of a rotationally symmetric object lie around its axis,
    and a rigid motion keeps that cyclic order (up to direction, since each cloud's plane normal
    has an arbitrary sign), so only the 2G dihedral maps are tried instead of all G! (8, not 24,
    for tables); maps that send neighbouring parts to opposite ones cannot be rigid.
    """
    g = len(query_centres)
    if g <= 2:
        return [np.array(p) for p in itertools.permutations(range(g))]
    q_order, c_order = cyclic_order(query_centres), cyclic_order(cad_centres)
    maps = []
    for direction in (1, -1):
        for shift in range(g):
            m = np.empty(g, dtype=np.int64)
            for pos, q_part in enumerate(q_order):
                m[q_part] = c_order[(shift + direction * pos) % g]
            maps.append(m)
    return maps
