"""The size from bounding boxes: the query's box along the registered axes over the model's."""

import numpy as np
import pytest

from model.shapes import generate
from service.geometry.distance import ChamferScorer
from service.geometry.rigid import UP, kabsch, random_rotation, rotation_about
from service.registration.extent_scale import box_diagonal, extent_size, size_by_extent
from service.registration.results import RegistrationResult


def _chair(size, seed=2, n=3000):
    rng = np.random.default_rng(seed)
    cad = generate("chair", seed).sample(4000, seed=0).astype(np.float64)
    rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, 3)
    query = size * generate("chair", seed).sample(n, seed=1) @ rot.T + trans
    return cad, query, rot, trans


@pytest.mark.parametrize("size", [0.6, 1.0, 1.7])
def test_the_boxes_give_the_size_of_a_scaled_shape(size):
    cad, query, rot, _ = _chair(size)
    assert extent_size(query, cad, rot) == pytest.approx(size, rel=0.01)


def test_a_pose_wrong_by_a_symmetry_sizes_it_right_too():
    cad, query, rot, _ = _chair(1.3)
    flipped = rot @ rotation_about(UP, np.pi)  # the model turned half a turn about its up axis
    assert extent_size(query, cad, flipped) == pytest.approx(extent_size(query, cad, rot))


def test_axes_a_few_degrees_off_are_turned_back_to_the_narrowest_box():
    cad, query, rot, _ = _chair(1.2)
    off = rotation_about(np.array([0.6, 0.0, 0.8]), np.radians(6.0)) @ rot
    assert box_diagonal(query, off) > 1.02 * box_diagonal(query, rot)  # a tilt widens the box
    assert extent_size(query, cad, off) == pytest.approx(1.2, rel=0.015)


def test_size_by_extent_rescales_a_rigid_result_about_the_query():
    cad, query, rot, trans = _chair(1.4)
    scorer = ChamferScorer(cad)
    centre = query.mean(axis=0)
    # A rigid pose of the unscaled model at the query's centroid: right R, the size left over.
    rigid_trans = centre - rot @ (np.linalg.inv(rot) @ (centre - trans) / 1.4)
    result = RegistrationResult(
        True, "", rot, rigid_trans, scorer.scd(query, rot, rigid_trans), np.inf, False, 1, 0, 0,
        (),
    )  # fmt: skip
    sized = size_by_extent(query, cad, scorer, result, (0.5, 2.0), 0.1, 10, kabsch)
    assert sized.scale == pytest.approx(1.4, rel=0.01)
    assert np.linalg.norm(sized.translation - trans) < 0.02
    assert sized.scd < result.scd
