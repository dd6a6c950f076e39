"""The two units of a request: the caller's, and the category's canonical one (its models
scaled to a median bounding-box diagonal of 1, category_scale), in which every stage runs, so
that the voxel size and the thresholds mean the same in every catalog. A query goes in once
(`to_canonical`); an answer comes out once (`hits_to_caller`, `result_to_caller`)."""

from dataclasses import replace

import numpy as np

from service.registration.results import RegistrationResult
from service.retrieval.search import Hit


def to_canonical(xyz: np.ndarray, scale: float) -> np.ndarray:
    """Points in the caller's units -> the category's canonical units."""
    return xyz / np.float32(scale)


def hits_to_caller(hits: tuple[Hit, ...], scale: float) -> tuple[Hit, ...]:
    """Canonical hits with their aligned Chamfer distances in the caller's units (descriptor
    distances have none)."""
    return tuple(h if h.chamfer is None else replace(h, chamfer=h.chamfer * scale) for h in hits)


def result_to_caller(
    result: RegistrationResult, scale: float, size: float = 1.0
) -> RegistrationResult:
    """A canonical-unit result with its lengths (p, SCDs) in the caller's units; R is unitless.
    size: what the query was divided by on top of the category's scale before registering
    ("scale": "estimate"; 1 otherwise), so the model's size s in the query is size times the
    result's own. The per-set candidates stay canonical: they are diagnostics."""
    length = scale * size  # exactly `scale` for size 1: a rigid answer is unchanged to the bit
    return replace(
        result,
        translation=result.translation * length,
        scd=result.scd * length,
        scd_before_refine=result.scd_before_refine * length,
        scale=result.scale * size,
        other_poses=tuple(
            replace(h, translation=h.translation * length, scd=h.scd * length, scale=h.scale * size)
            for h in result.other_poses
        ),
    )
