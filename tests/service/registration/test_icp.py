"""ICP: the compiled rigid and yaw-only loops against the Python loops they replaced, and what
they recover."""

from functools import partial

import numpy as np
import pytest

from model.shapes import generate
from service.geometry.distance import ChamferScorer
from service.geometry.kernels import kabsch_from_moments, pair_moments
from service.geometry.rigid import (
    UP,
    YawFit,
    kabsch,
    kabsch_about_axis,
    random_rotation,
    rotation_about,
    rotation_error_deg,
)
from service.registration.icp import icp_refine

REACH = 0.06


def _python_icp(query, cad, scorer, rot, trans, reach, steps, fit=None):
    """The per-step numpy loop kernels/icp.py's icp_pose replaced; with `fit`, that fit of the
    gathered float64 pairs instead of kabsch from their moments."""
    query64, cad64 = query.astype(np.float64), cad.astype(np.float64)
    for _ in range(steps):
        dist, nearest = scorer.nearest(query, rot, trans, bound=reach)
        close = dist < reach
        n, cad_mean, query_mean, cov = pair_moments(cad64, query64, nearest.astype(np.int64), close)
        if n < 3:
            break
        if fit is None:
            new_rot, new_trans = kabsch_from_moments(cad_mean, query_mean, cov)
        else:
            new_rot, new_trans = fit(cad64[nearest[close]], query64[close])
        moved = not (
            np.all(np.abs(new_rot - rot) <= 1e-5 + 1e-5 * np.abs(rot))
            and np.all(np.abs(new_trans - trans) <= 1e-6 + 1e-5 * np.abs(trans))
        )
        rot, trans = new_rot, new_trans
        if not moved:
            break
    return rot, trans


def _case(seed: int, turn_deg: float):
    rng = np.random.default_rng(seed)
    shape = generate(("chair", "table")[seed % 2], seed)
    cad = shape.sample(1500, seed=seed).astype(np.float32)
    rot, trans = random_rotation(rng), rng.uniform(-0.3, 0.3, size=3)
    query = (shape.sample(1200, seed=seed + 100) @ rot.T + trans).astype(np.float32)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(turn_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    nudge = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    return query, cad, rot, trans, nudge @ rot, trans + rng.normal(0, 0.01, size=3)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_compiled_loop_follows_the_python_loop(seed):
    query, cad, _, _, start_rot, start_trans = _case(seed, turn_deg=4.0)
    scorer = ChamferScorer(cad)
    for steps in (1, 5, 20):
        got = icp_refine(query, cad, scorer, start_rot, start_trans, REACH, steps)
        want = _python_icp(query, cad, scorer, start_rot, start_trans, REACH, steps)
        # The query's transform is numpy's matrix product in one and a loop in the other:
        # the same to rounding.
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g, w, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_icp_recovers_a_nudged_pose_and_a_yaw_only_fit_stays_upright(seed):
    query, cad, rot, trans, start_rot, start_trans = _case(seed, turn_deg=3.0)
    scorer = ChamferScorer(cad)
    before = rotation_error_deg(start_rot, rot)
    got_rot, got_trans = icp_refine(query, cad, scorer, start_rot, start_trans, REACH, 30)
    assert rotation_error_deg(got_rot, rot) < min(1.0, before / 2)
    assert np.linalg.norm(got_trans - trans) < 0.01
    # With gravity known the fit turns about `up` only: the model's up stays on it.
    up = rot @ np.array([0.0, 1.0, 0.0])
    yaw = partial(kabsch_about_axis, up=up)
    upright_rot, _ = icp_refine(query, cad, scorer, rot, trans, REACH, 10, fit=yaw)
    np.testing.assert_allclose(upright_rot @ np.array([0.0, 1.0, 0.0]), up, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_compiled_yaw_loop_follows_the_python_loop_and_keeps_up(seed):
    """YawFit runs the compiled loop (from the pairs' moments); the Python loop with
    kabsch_about_axis, the same fit, takes the same steps to rounding, and R @ UP = up."""
    query, cad, rot, trans, _, _ = _case(seed, turn_deg=0.0)
    up = rot @ UP
    # A start turned about up by 5 degrees, and moved.
    start_rot = rotation_about(up, np.radians(5.0)) @ rot
    start_trans = trans + np.array([0.01, -0.005, 0.008])
    scorer = ChamferScorer(cad)
    for steps in (1, 5, 20):
        got = icp_refine(query, cad, scorer, start_rot, start_trans, REACH, steps, YawFit(up))
        want = _python_icp(
            query, cad, scorer, start_rot, start_trans, REACH, steps,
            partial(kabsch_about_axis, up=up),
        )  # fmt: skip
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g, w, atol=1e-9)
        np.testing.assert_allclose(got[0] @ UP, up, atol=1e-12)
    assert rotation_error_deg(got[0], rot) < 1.0


def test_icp_refuses_non_finite_query_points():
    query, cad, _, _, start_rot, start_trans = _case(0, turn_deg=2.0)
    query[5, 1] = np.nan
    with pytest.raises(ValueError, match="ICP needs finite query points"):
        icp_refine(query, cad, ChamferScorer(cad), start_rot, start_trans, REACH, 5, kabsch)
