"""Geometric verification: RANSAC's runners-up and the feature-free principal-axes (or, with
gravity, yaw) poses, ranked by the coarse score of a query subsample in each model's distance
field; the best get a short ICP and the exact SCD, and compete with the sets' own poses."""

import time

import numpy as np

from service.geometry.rigid import (
    principal_axes_poses,
    principal_frame,
    rotation_error_deg,
    swept_about_axes,
    yaw_poses,
)
from service.registration.correspondences import Job
from service.registration.icp import icp_refine
from service.registration.params import EngineParams, RegisterOptions
from service.registration.ransac import inlier_mask
from service.registration.results import Candidate
from service.workers import Workers


def coarse_subsample(query_xyz: np.ndarray, n: int, seed: int) -> np.ndarray:
    """The query subsample (up to n points) of the coarse scores (screening, verification) and
    the short ICPs, drawn by its own generator of the request's seed."""
    rng = np.random.default_rng([seed, len(query_xyz), 7])
    n_sub = min(n, len(query_xyz))
    return query_xyz[rng.choice(len(query_xyz), n_sub, False)]


def with_principal_axes(query, cads, jobs: list[Job], pools, up, p: EngineParams) -> list:
    """Each model's unconstrained set also proposes feature-free poses, so that verification
    weighs them like RANSAC's: the 24 principal-axes poses (geometry.principal_axes_poses),
    or with `up`, whose poses must keep the model upright, `up_yaws` yaws about it
    (geometry.yaw_poses). Their inlier count is -1 until one is picked (counting them all on
    every pair costs more than the rest of verification)."""
    pools = list(pools)
    frame = principal_frame(query.xyz) if up is None else None  # the query's, once
    for j, (m, _, mapping, pairs) in enumerate(jobs):
        if mapping is not None or len(pairs) < 3:
            continue
        if frame is None:
            rot, trans = yaw_poses(query.xyz, cads[m][0].xyz, up, p.up_yaws)
        else:
            rot, trans = principal_axes_poses(query.xyz, cads[m][0].xyz, frame)
            if p.principal_axes_sweep > 1:
                more = swept_about_axes(rot, trans, *frame, p.principal_axes_sweep)
                rot = np.concatenate([rot, more[0]])
                trans = np.concatenate([trans, more[1]])
        count = np.full(len(rot), -1, np.int64)
        if pools[j] is not None:
            rot = np.concatenate([pools[j][0], rot])
            trans = np.concatenate([pools[j][1], trans])
            count = np.concatenate([pools[j][2], count])
        pools[j] = (rot, trans, count)
    return pools


def verify(
    query, cads, jobs: list[Job], pools, scorers, sub, opts: RegisterOptions, fit,
    p: EngineParams, workers: Workers, field_of,
):  # fmt: skip
    """Geometric verification of the RANSAC hypotheses, one extra candidate per pick.

    RANSAC ranks poses by feature inliers. Between different instances that often favours a
    wrong pose (a chair half-turned, back in front) while a right one is among the
    runners-up, and after ICP the right one scores the lower SCD. So every kept hypothesis
    of every set is scored by the truncated SCD of a query subsample, looked up in its
    model's distance field (field_of(cad)); the `verify_poses` best, one per rotation (within
    `ransac.distinct_deg` of a better one of the same model: the same pose), get a short ICP
    on the subsample when refining, and are scored by the exact SCD (scorers[m]) like the
    sets' own poses. Returns one entry per job (its best pick; None when none was), and
    whether it was skipped because the request's deadline had passed."""
    picks: list[Candidate | None] = [None] * len(jobs)
    if p.verify_poses <= 0:
        return picks, False
    if opts.deadline is not None and time.perf_counter() > opts.deadline:
        return picks, True  # out of time: RANSAC's own poses only
    thr_sq = p.ransac.distance**2
    same = p.ransac.distinct_deg  # nearer rotations of one model are one pose
    scored = []  # (coarse SCD, job, hypothesis)

    def coarse(j):
        field = field_of(cads[jobs[j][0]][0])
        return field.mean_distance(sub, pools[j][0], pools[j][1])

    pooled = [j for j, pool in enumerate(pools) if pool is not None and len(pool[0])]
    for j, scores in zip(pooled, workers.map(coarse, pooled), strict=True):
        scored += [(float(c), j, h) for h, c in enumerate(scores)]
    scored.sort(key=lambda x: x[:2])
    chosen: list[tuple[int, int]] = []  # (job, hypothesis) of the picks, best first
    for _, j, h in scored:
        if len(chosen) >= p.verify_poses:
            break
        m, rot = jobs[j][0], pools[j][0][h]
        if any(jobs[cj][0] == m and rotation_error_deg(pools[cj][0][ch], rot) < same
               for cj, ch in chosen):  # fmt: skip
            continue
        chosen.append((j, h))
    refine = opts.refine and p.icp_iterations > 0 and p.verify_icp_iterations > 0

    def check(pick) -> Candidate:  # the short ICP and the exact SCD of one pick
        j, h = pick
        m, _, mapping, pairs = jobs[j]
        rot, trans, count = pools[j][0][h], pools[j][1][h], int(pools[j][2][h])
        cad, scorer = cads[m][0], scorers[m]
        if count < 0:  # a principal-axes pose: its feature inliers, for the report
            src, dst = _paired(cad.xyz, query.xyz, pairs)
            count = int(inlier_mask(src, dst, rot, trans, thr_sq).sum())
        if refine:
            rot, trans = icp_refine(
                sub, cad.xyz, scorer, rot, trans, p.icp_distance, p.verify_icp_iterations, fit
            )
        scd = scorer.scd(query.xyz, rot, trans)
        return Candidate(mapping, True, rot, trans, scd, len(pairs), count)

    for (j, _), cand in zip(chosen, workers.map(check, chosen), strict=True):
        best = picks[j]
        if best is None or cand.scd < best.scd:
            picks[j] = cand
    return picks, False


def _paired(cad_xyz: np.ndarray, query_xyz: np.ndarray, pairs: np.ndarray):
    """The CAD and query points (P, 3) of the correspondences `pairs` (P, 2) of (query, CAD)
    indices; np.take, a quarter of fancy indexing's time at a table's 6,000 pairs."""
    return np.take(cad_xyz, pairs[:, 1], axis=0), np.take(query_xyz, pairs[:, 0], axis=0)
