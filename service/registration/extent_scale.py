"""The model's size from extents (``"scale": "estimate"``): the ratio of the query's bounding-box
diagonal along the registered model's axes to the model's own.

A fitted scale (an ICP with a similarity fit, the re-ranking's Chamfer search) matches
the model's surfaces to the query's, so it carries the two instances' differences in shape: a
chair whose back is taller than the model's fits at another size than its bounding box says.
Catalogs size their models by the bounding box (ShapeNet's are normalised to a unit diagonal),
and the query's box along the registered axes is the object's own, so its diagonal over the
model's is the size in the catalog's sense, free of the shape differences. The diagonal does not
change when the axes are permuted or flipped, so a pose that is wrong only by one of the
shape's symmetries sizes it right too.

A partial view shows less than the whole object, but a camera sees the object's silhouette
whole: along the axes across the line of sight the view spans the object, and along it the
legs and edges at the silhouette usually reach both ends (the sizes of `corsair eval`'s partial
views are within a few percent, docs/evaluation.md "Scale estimated"). A view cropped by its
frame or occluded by other objects is sized too small.
"""

import contextlib
from dataclasses import replace

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from service.geometry.distance import ChamferScorer
from service.registration.icp import polish
from service.registration.results import RegistrationResult

TAIL = 0.002  # the fraction of the points left out at each end of an axis (noise, stray points)
# The registered axes are a few degrees off; any tilt widens the box (a rectangle a x b turned
# by t has a squared diagonal a^2 + b^2 + 4ab sin t cos t), so the axes are turned, one axis at
# a time, to the narrowest box within TILT_DEG, in TILT_STEP_DEG steps.
TILT_DEG = 8.0
TILT_STEP_DEG = 1.0
TILT_ROUNDS = 2


def box_diagonal(xyz: np.ndarray, axes: np.ndarray) -> float:
    """The diagonal of xyz's robust bounding box along the columns of `axes` (3, 3)."""
    proj = np.asarray(xyz, np.float64) @ axes
    lo, hi = np.quantile(proj, TAIL, axis=0), np.quantile(proj, 1.0 - TAIL, axis=0)
    return float(np.linalg.norm(hi - lo))


def narrowest_box(xyz: np.ndarray, axes: np.ndarray) -> float:
    """box_diagonal of xyz along `axes` turned about each of them in turn (TILT_ROUNDS rounds)
    to the lowest within TILT_DEG. The points beyond the robust box along `axes` are left out
    once, and the rest's box is their convex hull's (the same extents, a few dozen points)."""
    xyz = np.asarray(xyz, np.float64)
    proj = xyz @ axes
    lo, hi = np.quantile(proj, TAIL, axis=0), np.quantile(proj, 1.0 - TAIL, axis=0)
    kept = xyz[((proj >= lo) & (proj <= hi)).all(axis=1)]
    with contextlib.suppress(QhullError):  # flat or too few points: their own extents
        kept = kept[ConvexHull(kept).vertices]
    angles = np.radians(np.arange(-TILT_DEG, TILT_DEG + 1e-9, TILT_STEP_DEG))
    cos, sin = np.cos(angles)[:, None], np.sin(angles)[:, None]
    best = float(np.linalg.norm(np.ptp(kept @ axes, axis=0)))
    for _ in range(TILT_ROUNDS):
        for a in range(3):
            b, c = (a + 1) % 3, (a + 2) % 3
            turned = np.repeat(axes[None], len(angles), axis=0)  # (A, 3, 3)
            turned[:, :, b] = cos * axes[:, b] + sin * axes[:, c]
            turned[:, :, c] = -sin * axes[:, b] + cos * axes[:, c]
            spans = np.ptp(np.einsum("nk,akj->anj", kept, turned), axis=1)  # (A, 3)
            diagonals = np.linalg.norm(spans, axis=1)
            i = int(np.argmin(diagonals))
            if diagonals[i] < best:
                best, axes = float(diagonals[i]), turned[i]
    return best


def extent_size(query_xyz: np.ndarray, cad_xyz: np.ndarray, rot: np.ndarray) -> float:
    """The size s of ``query ≈ s R cad + p`` that the boxes give: the query's narrowest diagonal
    near R's columns (the model's axes in the query) over the model's along its own (0: a flat
    model)."""
    own = box_diagonal(cad_xyz, np.eye(3))
    return narrowest_box(query_xyz, np.asarray(rot, np.float64)) / own if own > 0 else 0.0


def size_by_extent(
    query_xyz: np.ndarray,
    cad_xyz: np.ndarray,
    scorer: ChamferScorer,
    result: RegistrationResult,
    bounds,
    reach: float,
    iterations: int,
    fit,
) -> RegistrationResult:
    """The rigid `result` (scale 1) at the size extent_size gives, clamped to bounds: the model
    point at the query's centroid kept there, then the rigid ICP polish at that size (kept when
    it lowers the SCD). The SCD is in the query's units; `scale` holds the factor."""
    if not result.found:
        return result
    s = extent_size(query_xyz, cad_xyz, result.rotation)
    s = float(np.clip(s if s > 0 else 1.0, *bounds))
    centre = np.asarray(query_xyz, np.float64).mean(axis=0)
    trans = centre + s * (result.translation - centre)
    # The model's units: the query divided by s, where the rigid polish and its SCD live.
    shrunk = np.asarray(query_xyz, np.float64) / s
    at = replace(result, translation=trans / s, scd=scorer.scd(shrunk, result.rotation, trans / s))
    if iterations > 0:
        at = polish(shrunk, cad_xyz, scorer, at, reach, iterations, fit)
    return replace(at, translation=at.translation * s, scale=s, scd=at.scd * s)
