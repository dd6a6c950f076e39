"""Queries that name no category: the best-fitting category answers, and the pose is the one
the same request with that category gives."""

import numpy as np
import pytest

from model.shapes import generate
from service.errors import Conflict, InvalidRequest, UnknownCategory, UnknownModel
from service.geometry.rigid import random_rotation
from service.pipeline import Pipeline
from service.retrieval.categories import category_of, choose_category
from service.retrieval.search import Hit


@pytest.fixture(scope="module")
def pipeline(settings):
    return Pipeline.from_settings(settings)


def _posed(category, seed, n=3000):
    rot = random_rotation(np.random.default_rng(seed))
    return generate(category, seed).sample(n, seed=seed + 50) @ rot.T + [0.2, -0.1, 0.3]


@pytest.mark.parametrize("category", ["chair", "table"])
def test_the_right_category_is_chosen_and_registered_as_if_named(pipeline, category):
    query = _posed(category, 3)
    free = pipeline.register(query, None, seed=0)
    named = pipeline.register(query, category, seed=0)
    assert free.category == category and named.category_choice is None
    choice = free.category_choice
    assert choice.runner_up == ({"chair", "table"} - {category}).pop()
    assert 0 < choice.chamfer < choice.runner_up_chamfer
    # The same features, shortlist and seed: the same answer, to the bit.
    assert free.best.cad_id == named.best.cad_id and free.status == named.status
    np.testing.assert_array_equal(free.best.result.rotation, named.best.result.rotation)
    np.testing.assert_array_equal(free.best.result.translation, named.best.result.translation)
    assert free.retrieval_margin == named.retrieval_margin
    hits = pipeline.retrieve(query, None, k=2)
    assert hits.category == category and hits.hits == pipeline.retrieve(query, category, k=2).hits
    assert hits.category_choice == choice  # the same best model's distance, either way


def test_the_categories_compare_in_the_callers_units():
    class Cat:
        def __init__(self, category, scale):
            self.category, self.scale = category, scale

    # Canonical 0.02 at scale 1000 is 20 query units; canonical 0.05 at scale 1 is 0.05.
    ranked = [
        (Cat("big", 1000.0), "f", (Hit("a", 1.0, 0.02),)),
        (Cat("small", 1.0), "g", (Hit("b", 9.0, 0.05),)),
    ]
    cat, query, hits, choice = choose_category(ranked)
    assert (cat.category, query, choice.runner_up) == ("small", "g", "big")
    assert choice.chamfer == 0.05 and choice.runner_up_chamfer == 20.0


def test_a_named_model_gives_its_category(pipeline, small_index):
    out = pipeline.register(_posed("table", 2), None, "demo-table-0002", seed=0)
    assert out.category == "table" and out.category_choice is None
    with pytest.raises(UnknownModel, match="cad_id 'nope' is in no category of the index"):
        pipeline.register(_posed("table", 2), None, "nope")


def test_a_cad_id_in_two_categories_needs_its_category(pipeline):
    class Cat:
        def __init__(self, ids):
            self.ids = ids

        def __contains__(self, cad_id):
            return cad_id in self.ids

    class Index:
        categories = {"chair": Cat({"x"}), "stool": Cat({"x", "y"})}

    assert category_of("y", Index()) == "stool"
    with pytest.raises(Conflict, match=r"'x' is in several categories \(chair, stool\)"):
        category_of("x", Index())


def test_what_a_request_without_a_category_cannot_mean_is_refused(pipeline, settings):
    query = _posed("chair", 1)
    with pytest.raises(InvalidRequest, match="candidates are cad_ids of one category"):
        pipeline.register(query, None, candidates=["demo-chair-0001"])
    off = Pipeline.from_settings(
        settings.model_copy(
            update={"retrieval": settings.retrieval.model_copy(update={"rerank_pool": 0})}
        )
    )
    with pytest.raises(InvalidRequest, match=r"re-ranking is off \(retrieval.rerank_pool=0\)"):
        off.retrieve(query, None)
    empty = Pipeline(type(pipeline.index)({}), pipeline.extractors, pipeline.engine, settings)
    with pytest.raises(UnknownCategory, match="the index has no categories"):
        empty.register(query, None)
