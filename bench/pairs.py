"""The benchmark's query pairs: a demo catalog model and a query sampled from the same generated
shape (model `demo-<category>-<i:04d>` is `model.shapes.generate(category, i)`), resampled and
put under a random rigid pose; and the rotation error of an estimated pose, up to the shape's
symmetries. bench/run.py measures on them, bench/ab.py and bench/malloc.py register them."""

from dataclasses import dataclass

import numpy as np

from model.shapes import Shape, generate
from service.geometry.rigid import random_rotation, rotation_error_up_to_symmetry
from service.pipeline import Pipeline

QUERY_SEED = 10_000  # the query is sample seed 10_000 + i, the catalog's CAD model is seed i
CAD_POINTS = 5_000  # points per model in the demo catalog (model.demo.CAD_POINTS)


@dataclass(frozen=True)
class Pair:
    """A query cloud and the catalog model it was sampled from: ``query ≈ rot @ cad + trans``."""

    category: str
    cad_id: str
    shape: Shape
    query: np.ndarray  # xyz (N, 3) float32
    cad: np.ndarray  # xyz (CAD_POINTS, 3) float32, the points the catalog indexed
    rot: np.ndarray  # (3, 3)
    trans: np.ndarray  # (3,), query units


def make_pairs(n_pairs: int, n_points: int) -> list[Pair]:
    """n_pairs queries, chairs and tables alternating, model i = generate(category, i)."""
    pairs = []
    for j in range(n_pairs):
        category, i = ("chair", "table")[j % 2], j // 2
        shape = generate(category, i)
        rng = np.random.default_rng([QUERY_SEED, j])
        rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, size=3)
        query = (shape.sample(n_points, seed=QUERY_SEED + i) @ rot.T + trans).astype(np.float32)
        cad = shape.sample(CAD_POINTS, seed=i)
        pairs.append(Pair(category, f"demo-{category}-{i:04d}", shape, query, cad, rot, trans))
    return pairs


def check_catalog(pipeline: Pipeline, pairs: list[Pair]) -> None:
    """Fail early, and say why, when the index is not a demo catalog big enough for the pairs."""
    for pair in pairs:
        if pair.cad_id not in pipeline.category(pair.category):
            raise ValueError(
                f"{pair.cad_id} is not in the index; benchmark a demo catalog "
                "(`corsair index demo`) with enough models for --pairs"
            )


def rotation_error(pair: Pair, rot_est: np.ndarray) -> float:
    """RRE in degrees up to the shape's rotations about up; for a continuous rotation symmetry
    only the up axis is determined, so then the angle between the estimated and true up axes."""
    if not np.all(np.isfinite(rot_est)):
        return float("inf")
    if pair.shape.symmetry.rotation_order == 0:
        up_est, up_true = rot_est[:, 1], pair.rot[:, 1]  # R @ e_y
        return float(np.degrees(np.arccos(np.clip(up_est @ up_true, -1.0, 1.0))))
    return rotation_error_up_to_symmetry(rot_est, pair.rot, pair.shape.rotations_about_up())
