"""The shortlist's margin and the answer's units: what /register reports beside its pose."""

import pytest

from service.retrieval.search import Hit, retrieval_margin
from service.units import hits_to_caller


def test_the_margin_is_the_runner_ups_chamfer_minus_the_bests_when_re_ranked():
    hits = (Hit("a", 0.5, 0.010), Hit("b", 0.2, 0.025), Hit("c", 0.1, 0.001))
    assert retrieval_margin(hits) == pytest.approx(0.015)
    # The descriptor outvoted the Chamfer term: the margin is negative, not clipped.
    assert retrieval_margin(hits[1::-1]) == pytest.approx(-0.015)


def test_without_re_ranking_the_margin_is_the_descriptors_and_one_hit_has_none():
    assert retrieval_margin((Hit("a", 0.25), Hit("b", 0.75))) == pytest.approx(0.5)
    assert retrieval_margin((Hit("a", 0.25),)) is None


def test_hits_come_out_with_their_chamfer_in_the_callers_units_only():
    hits = hits_to_caller((Hit("a", 0.5, 0.01), Hit("b", 0.7)), scale=1000.0)
    assert hits == (Hit("a", 0.5, 10.0), Hit("b", 0.7))  # descriptor distances have no unit
