"""How much of Table III's ground truth a pose-invariant retrieval can see at all.

Precision@M counts the retrieved models among the query's M nearest database models by Chamfer
distance. This ranks the database by the Chamfer distance of the query's TRUE full shape, in
its exact canonical rotation, under other placements, and scores that ranking against each
relevance definition:

- `as placed, resampled`: the shapes where their files put them, other random points (the
  sampling noise of the definition itself);
- `centroids`: each shape moved to its centroid (what the eval scores retrieval against, and
  what the paper's code does before its Chamfer distance);
- `bounding-box centres`: each shape moved to the centre of its bounding box;
- `best translation`: the query moved by a few trimmed-ICP translation steps from the centroid
  alignment, so the Chamfer is near its minimum over translations;
- `centroids, best of 4 turns about up`: rotation known only up to a quarter turn.

A retrieval that sees the query only under a random pose (a descriptor, or a Chamfer after an
alignment it estimates) cannot do better than such an oracle of the same placement.

    python -m bench.eval.relevance          # both categories, the eval's 50 / 20 split
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from bench.eval import metrics
from bench.eval.data import default_data, load_folder

POINTS = 2048
Placement = Callable[[np.ndarray], np.ndarray]


def _centroid(x: np.ndarray) -> np.ndarray:
    return x - x.mean(0)


def _box_centre(x: np.ndarray) -> np.ndarray:
    return x - (x.min(0) + x.max(0)) / 2


def _chamfer(x: np.ndarray, y: np.ndarray, tree_y: cKDTree) -> float:
    return float(tree_y.query(x)[0].mean() + cKDTree(x).query(y)[0].mean())


def _best_translation(x: np.ndarray, y: np.ndarray, tree_y: cKDTree, steps: int = 10) -> float:
    """Chamfer after moving x by `steps` symmetric nearest-neighbour translation updates."""
    t = y.mean(0) - x.mean(0)
    for _ in range(steps):
        moved = x + t
        _, j = tree_y.query(moved)
        _, i = cKDTree(moved).query(y)
        t = t + 0.5 * ((y[j] - moved).mean(0) + (y - moved[i]).mean(0))
    return _chamfer(x + t, y, tree_y)


def _turns(x: np.ndarray, y: np.ndarray, tree_y: cKDTree) -> float:
    best = np.inf
    for k in range(4):
        c, s = np.cos(k * np.pi / 2), np.sin(k * np.pi / 2)
        r = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        best = min(best, _chamfer(x @ r.T, y, tree_y))
    return best


ORACLES: dict[str, tuple[Placement, Callable]] = {
    "as placed, resampled": (lambda x: x, _chamfer),
    "centroids": (_centroid, _chamfer),
    "bounding-box centres": (_box_centre, _chamfer),
    "best translation": (lambda x: x, _best_translation),
    "centroids, best of 4 turns about up": (_centroid, _turns),
}


def oracle_rankings(
    queries: list[np.ndarray], database: list[np.ndarray], seed: int = 1
) -> dict[str, list[list[int]]]:
    """{oracle: per query, the database ranked by that oracle's Chamfer distance}."""
    rng = np.random.default_rng(seed)
    pick = [x[rng.choice(len(x), min(POINTS, len(x)), replace=False)] for x in queries]
    db_pick = [y[rng.choice(len(y), min(POINTS, len(y)), replace=False)] for y in database]
    out = {}
    for name, (place, distance) in ORACLES.items():
        db = [place(y) for y in db_pick]
        trees = [cKDTree(y) for y in db]
        out[name] = [
            list(
                np.argsort(
                    [distance(place(x), y, t) for y, t in zip(db, trees, strict=True)],
                    kind="stable",
                )
            )
            for x in pick
        ]
    return out


def precision(rankings: dict[str, list[list[int]]], relevance: np.ndarray) -> dict[str, float]:
    """Precision@M (%) of each oracle's rankings against relevance (queries x database)."""
    m = metrics.m_of(relevance.shape[1])
    return {
        name: round(
            100 * float(np.mean([metrics.precision_at_m(r, relevance[q], m)
                                 for q, r in enumerate(ranked)])), 1
        )
        for name, ranked in rankings.items()
    }  # fmt: skip


def run(data: Path, database: int = 50, queries: int = 20) -> dict[str, dict[str, dict]]:
    """{category: {"as placed" | "centroids": {oracle: P@M %}}}: each oracle scored against
    the Chamfer matrix as placed and at the centroids."""
    out: dict[str, dict[str, dict]] = {}
    for split in load_folder(data, database, queries, "assumed"):
        qs, db = [q.xyz for q in split.queries], [x.xyz for x in split.database]
        rankings = oracle_rankings(qs, db)
        out[split.category] = {
            name: precision(rankings, metrics.chamfer_matrix(qs, db, centred=centred))
            for name, centred in (("as placed", False), ("centroids", True))
        }
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=default_data())
    parser.add_argument("--database", type=int, default=50)
    parser.add_argument("--queries", type=int, default=20)
    args = parser.parse_args(argv)
    if args.data is None:
        parser.error("needs real shapes (--data): generated ones are placed consistently")
    result = run(args.data, args.database, args.queries)
    print("| oracle ranking | relevance | " + " | ".join(result) + " |")
    print("|---|---|" + "---:|" * len(result))
    for rel in ("as placed", "centroids"):
        for name in ORACLES:
            cells = " | ".join(str(result[c][rel][name]) for c in result)
            print(f"| {name} | {rel} | {cells} |")


if __name__ == "__main__":
    main()
