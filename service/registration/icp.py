"""Point-to-point ICP polish of a RANSAC pose. Each step pairs the query points with their nearest
CAD points within the ICP distance, on the cell grid of the model's scorer (scd.BoundedNearest);
with the rigid fit
or a yaw about up (YawFit) the whole loop is one compiled call (kernels.icp_pose)."""

from dataclasses import replace

import numpy as np

from service.geometry.distance import ChamferScorer
from service.geometry.rigid import kabsch
from service.registration.kernels import icp as kernels
from service.registration.ransac import moments_frame
from service.registration.results import RegistrationResult


def icp_refine(
    query_xyz: np.ndarray,
    cad_xyz: np.ndarray,
    scorer: ChamferScorer,
    rot: np.ndarray,
    trans: np.ndarray,
    max_distance: float,
    iterations: int,
    fit=kabsch,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine ``query ≈ R @ cad + p`` by trimmed point-to-point ICP.

    Pairs farther apart than max_distance (input units) are left out, so the unseen or differing
    parts of a similar-but-not-identical CAD model do not pull the pose. `fit` is the same
    solver RANSAC used (e.g. yaw-only), so a constraint holds after the polish too.
    """
    rot, trans = np.ascontiguousarray(rot, np.float64), np.ascontiguousarray(trans, np.float64)
    frame = moments_frame(fit)
    if frame is not None:  # the whole loop compiled, on the scorer's grid of the ICP distance
        grid = scorer.bounded(max_distance)
        query64 = np.ascontiguousarray(query_xyz, np.float64)
        if not np.isfinite(query64).all():
            raise ValueError("ICP needs finite query points; got NaN or inf coordinates")
        return kernels.icp_pose(
            query64, *grid.layout, rot, trans, float(max_distance), int(iterations), frame
        )
    for _ in range(iterations):
        dist, nearest = scorer.nearest(query_xyz, rot, trans, bound=max_distance)
        close = dist < max_distance
        if close.sum() < 3:
            break
        new_rot, new_trans = fit(cad_xyz[nearest[close]], query_xyz[close])
        converged = _close(new_rot, rot, 1e-5) and _close(new_trans, trans, 1e-6)
        rot, trans = new_rot, new_trans
        if converged:
            break
    return rot, trans


def polish(
    query_xyz: np.ndarray,
    cad_xyz: np.ndarray,
    scorer: ChamferScorer,
    result: RegistrationResult,
    max_distance: float,
    iterations: int,
    fit=kabsch,
) -> RegistrationResult:
    """The registration's last step: icp_refine of the picked pose on the whole query, kept
    (refined=True) only when it lowers the exact SCD."""
    r2, t2 = icp_refine(
        query_xyz, cad_xyz, scorer, result.rotation, result.translation,
        max_distance, iterations, fit,
    )  # fmt: skip
    scd2 = scorer.scd(query_xyz, r2, t2)
    if scd2 >= result.scd:
        return result
    return replace(result, rotation=r2, translation=t2, scd=scd2, refined=True)


def _close(a: np.ndarray, b: np.ndarray, atol: float) -> bool:
    """np.allclose(a, b, atol=atol) for finite arrays, without its checks for inf and nan
    (half of an ICP iteration's overhead on a small subsample)."""
    return bool((np.abs(a - b) <= atol + 1e-5 * np.abs(b)).all())
