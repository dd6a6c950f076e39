"""The service on a catalog whose models' arrays are read on demand (index/model_cache.py), on
both stores (the `catalog` fixture): answers do not depend on the cache's budget, a request
whose models are evicted while it runs completes, a replaced model's new arrays are served
after the write, and the derived geometry stays within its own budget."""

import gc

import numpy as np
import pytest

from index.model_cache import ARRAYS
from model.shapes import generate
from service.features.base import Features
from service.geometry.cad_geometry import CadGeometry
from service.library import CadLibrary
from service.pipeline import Pipeline
from service.settings import Settings


def _settings(location: str, cache_mb: float, geometry_mb: float = 512.0) -> Settings:
    catalog = {"url": location, "cache_mb": cache_mb, "geometry_cache_mb": geometry_mb}
    return Settings(catalog=catalog, limits={"min_points": 32, "max_points": 20_000})


@pytest.fixture
def restore_budget():
    budget = ARRAYS.budget
    yield
    ARRAYS.clear()
    ARRAYS.resize(budget)


def _pose(out) -> np.ndarray:
    r = out.best.result
    return np.r_[r.rotation.ravel(), r.translation]


def test_answers_are_the_same_whatever_the_budget_even_evicted_in_flight(catalog, restore_budget):
    query = generate("chair", 3).sample(2000, seed=5)
    roomy = Pipeline.from_settings(_settings(catalog, 1024))
    expected = roomy.register(query, "chair", top_k=2, seed=0)
    # A budget of 0 keeps nothing: every read fetches from the store, and each request holds
    # what it read (its shortlist's arrays, then its candidates') until it answers.
    ARRAYS.clear()
    tight = Pipeline.from_settings(_settings(catalog, 0, geometry_mb=0))
    got = tight.register(query, "chair", top_k=2, seed=0)
    assert len(ARRAYS) == 0 and ARRAYS.nbytes == 0
    assert len(tight.engine.geometry) == 0
    assert got.best.cad_id == expected.best.cad_id
    assert np.array_equal(_pose(got), _pose(expected))
    assert got.best.result.scd == expected.best.result.scd


def test_a_replaced_model_is_served_with_its_new_arrays(catalog, restore_budget):
    pipeline = Pipeline.from_settings(_settings(catalog, 1024))
    library = CadLibrary(pipeline)
    try:
        cad_id = pipeline.index.categories["chair"].cad_ids[0]
        _, before = library.points(cad_id, "chair")
        pipeline.register(before, "chair", cad_id, seed=0)  # its arrays and geometry cached
        new_points = generate("chair", 41).sample(3000, seed=2)
        write = library.add(cad_id, "chair", new_points)
        assert not write.created
        model, after = library.points(cad_id, "chair")
        assert model.version == write.model.version
        expected = write.model.xyz * np.float32(pipeline.category("chair").scale)
        assert np.array_equal(after, expected) and not np.array_equal(after[:5], before[:5])
        ARRAYS.clear()  # read back from the store, at the new version
        _, again = library.points(cad_id, "chair")
        assert np.array_equal(again, expected)
        out = pipeline.register(new_points, "chair", cad_id, seed=0)
        assert out.status == "ok"
    finally:
        library.close()


def _model(seed: int) -> Features:
    xyz = generate("chair", seed).sample(1500, seed=seed).astype(np.float32)
    return Features(xyz, np.zeros((len(xyz), 4), np.float32), np.zeros(4, np.float32))


def test_the_geometry_cache_stays_within_its_budget():
    models = [_model(s) for s in range(6)]
    probe = CadGeometry(field_cell=0.03, truncate=0.12)
    probe.distance_field(models[0])
    one = probe.nbytes
    geometry = CadGeometry(field_cell=0.03, truncate=0.12, budget_bytes=int(2.5 * one))
    fields = []
    for m in models:
        fields.append(geometry.distance_field(m))
        geometry.scorer(m).bounded(0.05)  # the ICP grid, charged at the next read
        geometry.scorer(m)
        assert geometry.nbytes <= int(2.5 * one)
    assert len(geometry) < len(models)
    # An evicted model's field, held by its reader, still works; read again, it is rebuilt the
    # same.
    rebuilt = geometry.distance_field(models[0])
    assert rebuilt is not fields[0] and np.array_equal(rebuilt.grid, fields[0].grid)
    del models, fields, rebuilt, m
    gc.collect()
    assert len(geometry) == 0  # the models are gone: so is their geometry
