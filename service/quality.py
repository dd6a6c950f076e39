"""How good is an answer: the status of a registration and warnings about the query."""

import weakref

import numpy as np

from index.store import CategoryIndex
from service.features.base import bbox_diagonal
from service.registration.results import RegistrationResult
from service.settings import Settings

# Median bounding-box diagonal of each category's models, computed once per loaded category.
_diagonals: "weakref.WeakKeyDictionary[CategoryIndex, float]" = weakref.WeakKeyDictionary()


def catalog_diagonal(cat: CategoryIndex) -> float:
    if cat not in _diagonals:
        _diagonals[cat] = float(np.median([bbox_diagonal(cat.get(i).xyz) for i in cat.cad_ids]))
    return _diagonals[cat]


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
