"""Point-to-point ICP polish of a RANSAC pose, against the same KD-tree that scores SCD."""

import numpy as np

from service.registration import kernels
from service.registration.geometry import kabsch, kabsch_from_moments
from service.registration.scd import ChamferScorer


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
    # float64 once, for the compiled moments of each step's pairs (the default fit's inputs)
    query64 = np.ascontiguousarray(query_xyz, np.float64)
    cad64 = np.ascontiguousarray(cad_xyz, np.float64)
    for _ in range(iterations):
        dist, nearest = scorer.nearest(query_xyz, rot, trans, bound=max_distance)
        close = dist < max_distance
        if fit is kabsch:  # from the pairs' moments, without gathering them
            nearest = nearest.astype(np.int64, copy=False)  # the grid's already are
            n, cad_mean, query_mean, cov = kernels.pair_moments(cad64, query64, nearest, close)
            if n < 3:
                break
            new_rot, new_trans = kabsch_from_moments(cad_mean, query_mean, cov)
        else:
            if close.sum() < 3:
                break
            new_rot, new_trans = fit(cad_xyz[nearest[close]], query_xyz[close])
        converged = _close(new_rot, rot, 1e-5) and _close(new_trans, trans, 1e-6)
        rot, trans = new_rot, new_trans
        if converged:
            break
    return rot, trans


def _close(a: np.ndarray, b: np.ndarray, atol: float) -> bool:
    """np.allclose(a, b, atol=atol) for finite arrays, without its checks for inf and nan
    (half of an ICP iteration's overhead on a small subsample)."""
    return bool((np.abs(a - b) <= atol + 1e-5 * np.abs(b)).all())
