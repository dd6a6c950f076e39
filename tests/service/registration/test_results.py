"""A model's pick among its candidates (service/registration/results.py): the lowest SCD, and
the next distinct poses beside it."""

import numpy as np
import pytest

from service.geometry.rigid import UP, rotation_about
from service.registration.results import Candidate, best_of
from service.units import result_to_caller as to_caller_units


def _candidate(deg, scd, found=True):
    rot = rotation_about(UP, np.radians(deg))
    return Candidate(None, found, rot, np.full(3, deg), scd, 100, 50)


def test_other_poses_are_the_next_distinct_poses_by_scd():
    sets = (_candidate(0.0, 0.02), _candidate(5.0, 0.021), _candidate(90.0, 0.03))
    verified = (_candidate(180.0, 0.025), _candidate(97.0, 0.031), _candidate(45.0, 0.04))
    result = best_of(sets, verified, 2, False, n_others=2, distinct_deg=10.0)
    assert result.scd == 0.02 and np.allclose(result.translation, 0.0)
    # 5 deg is the same pose as the best; 97 deg the same as 90; 45 deg is third of the distinct.
    assert [h.scd for h in result.other_poses] == [0.025, 0.03]
    assert [h.translation[0] for h in result.other_poses] == [180.0, 90.0]
    assert best_of(sets, verified, 2, False, n_others=0).other_poses == ()
    everything = best_of(sets, verified, 2, False, n_others=8, distinct_deg=10.0)
    assert [h.scd for h in everything.other_poses] == [0.025, 0.03, 0.04]
    failed = best_of((_candidate(0.0, np.inf, found=False),), (), 2, False, n_others=2)
    assert not failed.found and failed.other_poses == ()


def test_other_poses_are_returned_in_the_callers_units():
    sets = (_candidate(0.0, 0.02), _candidate(90.0, 0.03))
    result = to_caller_units(best_of(sets, (), 2, False, n_others=2), 100.0)
    (other,) = result.other_poses
    assert other.scd == pytest.approx(3.0) and np.allclose(other.translation, 9000.0)
    np.testing.assert_array_equal(other.rotation, sets[1].rotation)
