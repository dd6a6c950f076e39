"""The similarity fit and the ICP polish with scale: they recover a known s, R, p."""

from functools import partial

import numpy as np
import pytest

from model.shapes import generate
from service.geometry.distance import ChamferScorer
from service.geometry.rigid import (
    UP,
    kabsch_about_axis,
    random_rotation,
    rotation_about,
    rotation_error_deg,
)
from service.registration.similarity import icp_similarity, scaled_scd, similarity_fit


def test_the_similarity_fit_recovers_an_exact_transform():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    rot, trans = random_rotation(rng), rng.normal(size=3)
    s, r, t = similarity_fit(src, 1.7 * src @ rot.T + trans)
    assert s == pytest.approx(1.7) and np.allclose(r, rot) and np.allclose(t, trans)
    s_clamped, *_ = similarity_fit(src, 1.7 * src @ rot.T + trans, bounds=(0.5, 1.5))
    assert s_clamped == 1.5


@pytest.mark.parametrize("size", [0.8, 1.25])
def test_icp_with_scale_recovers_a_similarity_transform_from_a_nearby_start(size):
    rng = np.random.default_rng(3)
    cad = generate("chair", 2).sample(4000, seed=0).astype(np.float64)
    rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, 3)
    query = size * generate("chair", 2).sample(3000, seed=1) @ rot.T + trans
    scorer = ChamferScorer(cad)
    start = rotation_about(rng.normal(size=3) / np.sqrt(3), np.radians(4.0)) @ rot
    s, r, t = icp_similarity(query, cad, scorer, 1.0, start, trans + 0.02, 0.1 * size, 60)
    assert abs(s / size - 1) < 0.01 and rotation_error_deg(r, rot) < 1.0
    assert np.linalg.norm(t - trans) < 0.01
    assert scaled_scd(scorer, query, s, r, t) < scaled_scd(scorer, query, 1.0, start, trans)


def test_icp_with_scale_and_up_keeps_the_model_upright():
    cad = generate("table", 1).sample(4000, seed=0).astype(np.float64)
    yaw = rotation_about(UP, 0.7)
    query = 1.3 * generate("table", 1).sample(3000, seed=1) @ yaw.T + [0.1, 0.0, 0.2]
    fit = partial(kabsch_about_axis, up=UP)
    start = rotation_about(UP, 0.75)
    s, r, _ = icp_similarity(query, cad, ChamferScorer(cad), 1.1, start, np.zeros(3), 0.15, 60,
                             (0.5, 2.0), fit)  # fmt: skip
    assert abs(s / 1.3 - 1) < 0.02 and np.allclose(r @ UP, UP, atol=1e-6)
    assert rotation_error_deg(r, yaw) < 2.0
