"""The scale of a registration, for requests that let it vary (``"scale": "estimate"``): the
similarity fit of Umeyama (1991) and a point-to-point ICP polish with it,
``query ≈ s * R @ cad + p``.

The rigid pipeline runs first on the query rescaled to the model's size (the scale search of
the re-ranking, service/retrieval/scale_search.py); this polish then corrects what is left of
the scale, clamped to the caller's prior range, and is kept only when it lowers the SCD in the
query's own units (a distance in the model's units would reward a query shrunk onto a part).
"""

from dataclasses import replace

import numpy as np

from service.geometry.distance import ChamferScorer
from service.geometry.rigid import kabsch
from service.registration.results import RegistrationResult


def similarity_fit(src: np.ndarray, dst: np.ndarray, bounds=(0.0, np.inf), fit=kabsch):
    """s, R, p minimising sum ||dst - (s R src + p)||^2 (Umeyama), R from `fit` (kabsch, or a
    yaw-only solver: its rotation does not depend on s, since for s > 0 the cross term that R
    maximises only scales), s clamped to `bounds`. src, dst: (N, 3), N >= 3."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    rot, _ = fit(src, dst)
    src_mean, dst_mean = src.mean(axis=0), dst.mean(axis=0)
    sc, dc = src - src_mean, dst - dst_mean
    spread = float((sc * sc).sum())
    scale = float((dc * (sc @ rot.T)).sum()) / spread if spread > 0 else 1.0
    scale = float(np.clip(scale, *bounds))
    return scale, rot, dst_mean - scale * rot @ src_mean


def scaled_scd(scorer: ChamferScorer, query_xyz, scale: float, rot, trans) -> float:
    """SCD d(X, s R Y + p) in the query's units: the model's KD-tree sees the query divided by s,
    so its distances (model units) times s."""
    return scale * scorer.scd(query_xyz / scale, rot, trans / scale)


def icp_similarity(
    query_xyz: np.ndarray,
    cad_xyz: np.ndarray,
    scorer: ChamferScorer,
    scale: float,
    rot: np.ndarray,
    trans: np.ndarray,
    max_distance: float,
    iterations: int,
    bounds=(0.0, np.inf),
    fit=kabsch,
):
    """Trimmed point-to-point ICP of ``query ≈ s R cad + p`` with a similarity fit per step.

    Each query point pairs with its nearest model point within max_distance (query units), so
    the model's unseen side takes no part: on a partial view the pairs cover the visible part
    of the model only, and s is fitted between like extents. Returns (s, R, p)."""
    query_xyz = np.asarray(query_xyz, np.float64)
    rot, trans = np.asarray(rot, np.float64), np.asarray(trans, np.float64)
    for _ in range(iterations):
        dist, nearest = scorer.nearest(query_xyz / scale, rot, trans / scale)
        close = dist * scale < max_distance
        if close.sum() < 3:
            break
        new = similarity_fit(cad_xyz[nearest[close]], query_xyz[close], bounds, fit)
        done = abs(new[0] - scale) < 1e-6 * scale and np.abs(new[1] - rot).max() < 1e-6
        scale, rot, trans = new
        if done:
            break
    return scale, rot, trans


def polish_scale(
    query_xyz: np.ndarray,
    cad_xyz: np.ndarray,
    scorer: ChamferScorer,
    result: RegistrationResult,
    max_distance: float,
    iterations: int,
    bounds,
    fit=kabsch,
) -> RegistrationResult:
    """The rigid result (scale 1 in the frame it was registered in) polished with scale, kept
    only when it lowers the SCD in the query's units; `scale` holds the factor found."""
    if not result.found or iterations <= 0:
        return result
    s, r2, t2 = icp_similarity(
        query_xyz, cad_xyz, scorer, result.scale, result.rotation, result.translation,
        max_distance, iterations, bounds, fit,
    )  # fmt: skip
    scd2 = scaled_scd(scorer, query_xyz, s, r2, t2)
    if scd2 >= result.scd:
        return result
    return replace(result, rotation=r2, translation=t2, scale=s, scd=scd2, refined=True)
