"""Demo scans: a catalog model as a depth sensor would see it, under a random pose.

GET /demo/scan answers one, so a person trying the service (the viewer's "demo scan") has a
query whose true pose is known: the scan is the model's stored points in query units (its
category's scale), optionally only the part visible from a random viewpoint, with sensor noise,
posed by a random rigid transform and optionally resized by `scale` (a robot's metric scan of a
normalised CAD model). ``scan ≈ scale * rotation @ cad + translation`` is the truth a
registration should recover. Everything is drawn from `seed`: one seed, one scan.
"""

from dataclasses import dataclass

import numpy as np

from index.store import CadIndex
from service.errors import Conflict, InvalidRequest, UnknownCategory, UnknownModel
from service.pointcloud.views import diagonal, partial_view, posed, random_pose, subsample

NOISE = 0.005  # std of the sensor noise, in diagonals of the model (the evaluation's)


@dataclass(frozen=True)
class Scan:
    category: str
    cad_id: str
    partial: bool
    seed: int
    xyz: np.ndarray  # (N, 3) float32, query units
    rotation: np.ndarray  # the truth: xyz ≈ scale * rotation @ cad + translation
    translation: np.ndarray
    scale: float = 1.0


def demo_scan(
    index: CadIndex,
    *,
    category: str | None = None,
    cad_id: str | None = None,
    partial: bool = False,
    seed: int = 0,
    n_points: int = 5000,
    noise: float = NOISE,
    scale: float = 1.0,
) -> Scan:
    """A scan of `cad_id` (default: one drawn from `seed`) of `category` (default: the one that
    holds cad_id, else one drawn from `seed`): at most `n_points` of its stored points."""
    if n_points < 1:
        raise InvalidRequest(f"n_points must be >= 1; got {n_points}")
    if not 0.1 <= scale <= 10:
        raise InvalidRequest(f"scale must be between 0.1 and 10; got {scale}")
    if not 0 <= noise <= 0.1:
        raise InvalidRequest(f"noise must be between 0 and 0.1 diagonals; got {noise}")
    rng = np.random.default_rng(seed)
    cat_name = category or _category_of(index, cad_id, rng)
    cat = index.categories.get(cat_name)
    if cat is None:
        known = ", ".join(sorted(index.categories)) or "none"
        raise UnknownCategory(f"category {cat_name!r} is not in the index; known: {known}")
    ids = cat.cad_ids
    cad_id = cad_id if cad_id is not None else ids[int(rng.integers(len(ids)))]
    if cad_id not in cat:
        raise UnknownModel(f"cad_id {cad_id!r} is not in category {cat_name!r}")
    cad = cat.get(cad_id).xyz.astype(np.float64) * cat.scale
    if partial:
        seen = partial_view(cad, rng, noise, n_points)
    else:
        seen = subsample(cad, n_points, rng)
        seen = seen + rng.normal(scale=noise * diagonal(cad), size=seen.shape)
    rotation, translation = random_pose(rng, scale * diagonal(cad))
    return Scan(cat_name, cad_id, partial, seed, posed(scale * seen, rotation, translation),
                rotation, translation, scale)  # fmt: skip


def _category_of(index: CadIndex, cad_id: str | None, rng: np.random.Generator) -> str:
    names = sorted(index.categories)
    if not names:
        raise UnknownCategory("the index has no categories")
    if cad_id is None:
        return names[int(rng.integers(len(names)))]
    holders = [n for n in names if cad_id in index.categories[n]]
    if not holders:
        raise UnknownModel(f"cad_id {cad_id!r} is not in the index")
    if len(holders) > 1:
        raise Conflict(
            f"cad_id {cad_id!r} is in several categories ({', '.join(holders)}); "
            "pass ?category= to choose one"
        )
    return holders[0]
