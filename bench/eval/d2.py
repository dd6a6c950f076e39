"""The classical retrieval baseline of Table III: the D2 shape distribution (Osada et al. 2002).

A cloud's D2 is the histogram of the distances between random pairs of its points, normalised to
sum to 1; two clouds are compared by the L1 distance between their histograms, and the database
is ranked by it, nearest first. Distances between points do not change under a rotation or a
translation, so D2 is invariant to the pose by construction; it is not invariant to scale, which
it does not need to be here: eval queries and database models are in the same (data) units.

The bins are the same for the query and every database model of a category: D2_BINS equal bins
on [0, the largest bounding-box diagonal of the category's database models] (no pair of points of
a database model is farther apart); a longer distance of a query counts in the last bin.
"""

import time
from dataclasses import dataclass

import numpy as np

from service.pointcloud.views import diagonal

D2_PAIRS = 20_000  # random point pairs per cloud
D2_BINS = 64
D2_SEED = 0  # the pairs are drawn from this seed, so a cloud always has the same histogram
D2_LABEL = "D2 shape distribution (Osada et al. 2002)"


def d2_histogram(
    xyz: np.ndarray,
    max_distance: float,
    pairs: int = D2_PAIRS,
    bins: int = D2_BINS,
    seed: int = D2_SEED,
) -> np.ndarray:
    """(bins,) float64 summing to 1: the distances between `pairs` random pairs of distinct
    points of xyz (N, 3), in `bins` equal bins on [0, max_distance], longer ones in the last.
    The pairs depend only on N and seed, so the same points moved rigidly give the same pairs."""
    xyz = np.asarray(xyz, dtype=np.float64)
    n = len(xyz)
    if n < 2 or not max_distance > 0:
        raise ValueError("D2 needs at least two points and a positive max_distance")
    rng = np.random.default_rng(seed)
    i = rng.integers(0, n, size=pairs)
    j = (i + rng.integers(1, n, size=pairs)) % n  # never i itself
    dist = np.linalg.norm(xyz[i] - xyz[j], axis=1)
    b = np.minimum((dist * (bins / max_distance)).astype(np.int64), bins - 1)
    return np.bincount(b, minlength=bins) / pairs


def l1(query: np.ndarray, database: np.ndarray) -> np.ndarray:
    """L1 distances between one histogram (bins,) and each row of database (models, bins)."""
    return np.abs(database - query[None, :]).sum(axis=1)


@dataclass(frozen=True)
class D2Category:
    """The D2 of every database model of one category, on the category's bins."""

    cad_ids: tuple[str, ...]
    histograms: np.ndarray  # (models, D2_BINS)
    max_distance: float  # the bins' upper end, data units

    @classmethod
    def build(cls, cad_ids, clouds) -> "D2Category":
        max_distance = max(diagonal(np.asarray(c)) for c in clouds)
        hists = np.stack([d2_histogram(c, max_distance) for c in clouds])
        return cls(tuple(cad_ids), hists, max_distance)

    def rank(self, points: np.ndarray) -> list[str]:
        """Every cad_id, nearest (by L1 between the D2 histograms) first."""
        dist = l1(d2_histogram(points, self.max_distance), self.histograms)
        return [self.cad_ids[i] for i in np.argsort(dist, kind="stable")]


@dataclass(frozen=True)
class D2Retrieval:
    """D2 retrieval over the database of every category, with the same call as ours."""

    categories: dict[str, D2Category]

    @classmethod
    def build(cls, splits) -> "D2Retrieval":
        return cls(
            {
                s.category: D2Category.build(
                    [x.shape_id for x in s.database], [x.xyz for x in s.database]
                )
                for s in splits
            }
        )

    def retrieve(self, points: np.ndarray, category: str, k: int) -> tuple[list[str], float]:
        """The k nearest cad_ids and the milliseconds it took (the query's D2 and the ranking)."""
        start = time.perf_counter()
        hits = self.categories[category].rank(points)[:k]
        return hits, 1000 * (time.perf_counter() - start)

    def describe(self) -> dict:
        return {
            "pairs": D2_PAIRS,
            "bins": D2_BINS,
            "seed": D2_SEED,
            "max_distance": {c: round(x.max_distance, 6) for c, x in self.categories.items()},
        }
