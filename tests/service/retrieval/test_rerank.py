import numpy as np
import pytest

from model.shapes import generate
from service.errors import InvalidRequest
from service.features.base import Features
from service.geometry.distance import DistanceField, NearestPoint
from service.geometry.rigid import (
    UP,
    principal_axes_poses,
    principal_frame,
    random_rotation,
    rotation_about,
)
from service.pipeline import Pipeline
from service.pointcloud.voxels import voxel_downsample
from service.retrieval.rerank import RerankParams, ShapeReranker, aligned_chamfer, spread_subsample

VOXEL, TRUNCATE = 0.03, 0.12


def _cloud(category, seed, n=4000, sample_seed=0):
    return voxel_downsample(generate(category, seed).sample(n, seed=sample_seed), VOXEL)


def _features(xyz):
    return Features(xyz, np.zeros((len(xyz), 1), np.float32), np.zeros(4, np.float32))


def _field(xyz):
    return DistanceField(xyz, NearestPoint(xyz), VOXEL, TRUNCATE)


def _posed(xyz, seed):
    rng = np.random.default_rng(seed)
    return (xyz @ random_rotation(rng).T + rng.uniform(-0.5, 0.5, 3)).astype(np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_posed_resampled_copy_is_nearer_than_other_chairs(seed):
    cad = _cloud("chair", 3)
    query = _posed(_cloud("chair", 3, sample_seed=seed + 10), seed)
    q_field = DistanceField(query, NearestPoint(query), 2 * VOXEL, TRUNCATE)
    frame = principal_frame(query)

    def chamfer(cad):
        poses = principal_axes_poses(query, cad, frame)
        subs = spread_subsample(query, 256), spread_subsample(cad, 256)
        return aligned_chamfer(subs[0], q_field, subs[1], _field(cad), *poses)

    same = chamfer(cad)
    # Within the two lookups' rounding (half a cell diagonal each) of 0.
    assert same < 0.5 * np.sqrt(3) * (VOXEL + 2 * VOXEL)
    assert same < min(chamfer(_cloud("chair", s)) for s in (0, 1, 5, 6))


def test_the_shapes_overrule_a_descriptor_that_ranks_the_right_model_last():
    models = [_features(_cloud("table", s)) for s in range(5)]
    query = _features(_posed(_cloud("table", 2, sample_seed=7), 3))
    fields = {id(m.xyz): _field(m.xyz) for m in models}
    distances = np.array([0.1, 0.1, 0.3, 0.1, 0.1])  # model 2, the query's, looks worst
    shapes_only = ShapeReranker(RerankParams(5, 256, 0.0), lambda m: fields[id(m.xyz)])
    order, chamfer = shapes_only.rerank(query, models, distances)
    assert order[0] == 2 and chamfer.argmin() == 2
    descriptor_only = ShapeReranker(RerankParams(5, 256, 1e6), lambda m: fields[id(m.xyz)])
    assert descriptor_only.rerank(query, models, distances)[0][-1] == 2


def test_a_query_in_the_wrong_units_gets_a_bounded_field():
    model = _features(_cloud("chair", 0))
    query = _features(_cloud("chair", 0) * 1000.0)  # millimetres against metres
    reranker = ShapeReranker(RerankParams(2, 64, 0.5), lambda m: _field(m.xyz))
    order, chamfer = reranker.rerank(query, [model, model], [0.1, 0.2])
    assert chamfer == pytest.approx([2 * TRUNCATE] * 2, abs=1e-3)  # nothing near: truncated


@pytest.mark.parametrize(("pool", "points", "weight"), [(5, 4, 0.5), (5, 64, -1.0)])
def test_bad_parameters_are_refused(pool, points, weight):
    with pytest.raises(ValueError, match="points >= 8 and a non-negative descriptor_weight"):
        ShapeReranker(RerankParams(pool, points, weight), lambda m: None)


def test_retrieval_reports_chamfer_in_caller_units_and_can_be_turned_off(settings):
    points = generate("table", 2).sample(3000, seed=4)
    on = Pipeline.from_settings(settings).retrieve(points, "table", k=3)
    assert on.hits[0].cad_id == "demo-table-0002" and "rerank" in on.timing_ms
    assert all(h.chamfer is not None and h.chamfer >= 0 for h in on.hits)
    off_settings = settings.model_copy(
        update={"retrieval": settings.retrieval.model_copy(update={"rerank_pool": 0})}
    )
    off = Pipeline.from_settings(off_settings).retrieve(points, "table", k=3)
    assert all(h.chamfer is None for h in off.hits) and "rerank" not in off.timing_ms
    distances = [h.distance for h in off.hits]
    assert distances == sorted(distances)


def test_with_up_the_models_are_aligned_upright_only():
    # A query lying on its side, up = the model's +y turned into the query frame: aligned
    # upright, its own model is found; told a wrong up (its -y), the fit gets much worse.
    models = [_features(_cloud("chair", s)) for s in range(4)]
    tilt = rotation_about(np.array([1.0, 0.0, 0.0]), np.radians(90.0))
    rot = rotation_about(tilt @ UP, np.radians(70.0)) @ tilt
    query = _features((_cloud("chair", 1, sample_seed=3) @ rot.T).astype(np.float32))
    fields = {id(m.xyz): _field(m.xyz) for m in models}
    reranker = ShapeReranker(RerankParams(4, 256, 0.0), lambda m: fields[id(m.xyz)])
    order, right = reranker.rerank(query, models, np.ones(4), up=rot @ UP)
    assert order[0] == 1 and right[1] < 0.5 * np.sqrt(3) * 3 * VOXEL
    _, wrong = reranker.rerank(query, models, np.ones(4), up=-(rot @ UP))
    assert wrong[1] > 2 * right[1]


def test_retrieval_with_up_checks_it_and_uses_it(settings):
    pipeline = Pipeline.from_settings(settings)
    points = generate("table", 2).sample(3000, seed=4)
    hits = pipeline.retrieve(points, "table", k=3, up=[0.0, 2.0, 0.0]).hits
    assert hits[0].cad_id == "demo-table-0002"
    with pytest.raises(InvalidRequest, match="up must be 3 finite numbers, not all zero"):
        pipeline.retrieve(points, "table", k=3, up=[0.0, 0.0, 0.0])


def test_the_per_model_cache_lets_a_dropped_model_go():
    import gc

    models = [_features(_cloud("table", s)) for s in range(2)]
    reranker = ShapeReranker(RerankParams(2, 64, 0.5), lambda m: _field(m.xyz))
    query = _features(_cloud("table", 0, sample_seed=1))
    reranker.rerank(query, models, [0.1, 0.2])
    assert len(reranker._models._entries) == 2
    del models
    gc.collect()
    assert not reranker._models._entries
