"""One cache of each model's geometry, read by both the re-ranking and the registration."""

import gc

import numpy as np

from model.shapes import generate
from service.features.base import Features
from service.geometry.cad_geometry import CadGeometry


def _model(seed: int) -> Features:
    xyz = generate("chair", seed).sample(1500, seed=seed).astype(np.float32)
    return Features(xyz, np.zeros((len(xyz), 4), np.float32), np.zeros(4, np.float32))


def test_a_models_field_is_computed_once_and_dropped_with_the_model():
    geometry = CadGeometry(field_cell=0.03, truncate=0.12)
    model = _model(1)
    first = geometry.distance_field(model)
    assert geometry.distance_field(model) is first and len(geometry) == 1
    assert (first.cell, first.truncate) == (0.03, 0.12)
    del model
    gc.collect()
    assert len(geometry) == 0


def test_retrieval_warms_the_fields_registration_reads(small_index, settings):
    from service.pipeline import Pipeline

    pipeline = Pipeline.from_settings(settings)
    query = generate("chair", 3).sample(2000, seed=5)
    hits = pipeline.retrieve(query, "chair", k=1).hits
    assert hits[0].chamfer is not None  # re-ranked: the pool's fields are in the cache now
    held = len(pipeline.engine.geometry)
    assert held >= 2
    pipeline.register(query, "chair", hits[0].cad_id, seed=0)
    assert len(pipeline.engine.geometry) == held  # the named model's field was there already
