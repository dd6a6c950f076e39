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


def kmeans(xyz: np.ndarray, g: int, rng: np.random.Generator, iterations: int = 20):
    """Plain Lloyd k-means with k-means++ seeding; returns centres (g, 3). Deterministic per rng."""
    centres = [xyz[rng.integers(len(xyz))]]
    for _ in range(1, g):
        d2 = np.min(((xyz[:, None] - np.array(centres)[None]) ** 2).sum(-1), axis=1)
        total = d2.sum()
        pick = rng.choice(len(xyz), p=d2 / total) if total > 0 else rng.integers(len(xyz))
        centres.append(xyz[pick])
    c = np.array(centres, dtype=np.float64)
    for _ in range(iterations):
        labels = assign(xyz, c)
        new = np.array(
            [xyz[labels == j].mean(0) if (labels == j).any() else c[j] for j in range(g)]
        )
        if np.allclose(new, c):
            break
        c = new
    return c


def assign(xyz: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Index of the nearest centre for every point (the decision boundaries of G-means)."""
    return np.argmin(((xyz[:, None, :] - centres[None]) ** 2).sum(-1), axis=1)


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
    candidates, separated = [], []
    spread = float(np.sqrt(((xyz - xyz.mean(0)) ** 2).sum(1).mean()))
    for row in neighbour_idx:
        centres = kmeans(xyz[row].astype(np.float64), g, rng)
        labels = assign(xyz, centres)
        std = float(np.std(np.bincount(labels, minlength=g)))
        candidates.append(Segmentation(labels, centres, std))
        if _min_distance(centres) >= min_separation * spread:
            separated.append(candidates[-1])
    # The first of equally even splits, among those whose centres sit on distinct copies.
    return min(separated or candidates, key=lambda s: s.size_std)


def _min_distance(centres: np.ndarray) -> float:
    d = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    return float(d[np.triu_indices(len(centres), 1)].min())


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
