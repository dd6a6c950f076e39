"""How good is an answer: the status of a registration and warnings about the query."""

import weakref

import numpy as np

from index import model_cache
from index.store import CategoryIndex
from service.features.base import bbox_diagonal
from service.registration.results import RegistrationResult
from service.settings import Settings

# The median bounding-box diagonal of a category is taken over at most this many of its models,
# evenly spaced in its order: a warning needs the category's typical size, not every model's
# arrays (a catalog of 100,000 models would read them all).
DIAGONAL_SAMPLE = 200
# Computed again when the category's size has moved by this fraction since: a delta's snapshot
# shares its category's rows (`lineage`), and one model more does not move a median.
DIAGONAL_DRIFT = 0.1
_diagonals: "weakref.WeakKeyDictionary[object, tuple[int, float]]" = weakref.WeakKeyDictionary()


def catalog_diagonal(cat: CategoryIndex) -> float:
    """The median bounding-box diagonal of the category's models (of DIAGONAL_SAMPLE of them,
    evenly spaced, in a larger category), in its canonical units."""
    held = _diagonals.get(cat.lineage)
    if held is not None and abs(len(cat) - held[0]) <= DIAGONAL_DRIFT * held[0]:
        return held[1]
    ids = cat.cad_ids
    if len(ids) > DIAGONAL_SAMPLE:
        step = len(ids) / DIAGONAL_SAMPLE
        ids = [ids[int(i * step)] for i in range(DIAGONAL_SAMPLE)]
    models = [cat.get(i) for i in ids]
    model_cache.prefetch(models)  # one query for the sample from a database
    value = float(np.median([bbox_diagonal(m.xyz) for m in models]))
    _diagonals[cat.lineage] = (len(cat), value)
    return value


def assess(result: RegistrationResult, settings: Settings, voxel: float) -> tuple[str, str]:
    """("ok" | "low_confidence" | "failed", reason). The SCD is the registration's own score:
    a posed model that leaves query points farther than a voxel or two away does not explain
    the query, whatever RANSAC's inlier count says."""
    q = settings.quality
    if not result.found:
        return "failed", result.reason
    limit = q.low_confidence_scd_voxels * voxel
    if result.scd > limit:
        return "low_confidence", (
            f"SCD {result.scd:.4g} exceeds {limit:.4g} ({q.low_confidence_scd_voxels:g} voxels): "
            "the posed model does not cover the query well"
        )
    if result.n_inliers < q.min_inliers:
        return "low_confidence", (
            f"only {result.n_inliers} RANSAC inliers (fewer than {q.min_inliers})"
        )
    return "ok", ""


def extent_warning(query_xyz: np.ndarray, cat: CategoryIndex, low=0.2, high=2.0) -> str:
    """A warning when the query's size is implausible next to the category's models (wrong
    units, or a cloud that holds more than one object); empty when it looks right."""
    ratio = bbox_diagonal(query_xyz) / max(catalog_diagonal(cat), 1e-12)
    if low <= ratio <= high:
        return ""
    return (
        f"the query's bounding-box diagonal is {ratio:.3g} x the median of the {cat.category!r} "
        "models; are the query and the CAD models in the same units?"
    )
