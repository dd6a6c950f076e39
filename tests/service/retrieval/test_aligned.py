import numpy as np
import pytest

from model.shapes import generate
from service.features.base import Features
from service.geometry.distance import DistanceField, NearestPoint
from service.geometry.rigid import (
    UP,
    principal_axes_poses,
    principal_frame,
    random_rotation,
    yaw_poses,
)
from service.pointcloud.voxels import voxel_downsample
from service.retrieval.aligned import QueryField, aligned_chamfers, shortlist_poses
from service.retrieval.rerank import (
    BACKWARD_POSES,
    UP_YAWS,
    RerankParams,
    ShapeReranker,
    aligned_chamfer,
    spread_subsample,
)

VOXEL, TRUNCATE = 0.03, 0.12


def _cloud(category, seed, n=4000, sample_seed=0):
    return voxel_downsample(generate(category, seed).sample(n, seed=sample_seed), VOXEL)


def _posed(xyz, seed, keep_half=False):
    rng = np.random.default_rng(seed)
    if keep_half:  # a partial view: the points on one side of a random plane
        xyz = xyz[(xyz - xyz.mean(axis=0)) @ rng.normal(size=3) > 0]
    return (xyz @ random_rotation(rng).T + rng.uniform(-0.5, 0.5, 3)).astype(np.float32)


def _field(xyz, cell=VOXEL):
    return DistanceField(xyz, NearestPoint(xyz), cell, TRUNCATE)


@pytest.mark.parametrize(("seed", "scale"), [(0, 1.0), (1, 1.0), (2, 1000.0)])
def test_the_query_field_is_the_distance_field_to_the_bit(seed, scale):
    query = _posed(_cloud("table", seed), seed, keep_half=seed == 1) * np.float32(scale)
    # Coarser for a query in the wrong units, as the re-ranking makes it (100,000 nodes).
    cell = max(2 * VOXEL, float(np.cbrt(np.prod(np.ptp(query, axis=0) + 2 * TRUNCATE) / 1e5)))
    ours, theirs = QueryField(query, cell, TRUNCATE), _field(query, cell)
    assert np.array_equal(ours.grid.view(np.uint16), theirs.grid.view(np.uint16))
    assert np.array_equal(ours.origin, theirs.origin) and ours.cell == theirs.cell


@pytest.mark.parametrize("category", ["chair", "table"])
@pytest.mark.parametrize("upright", [False, True])
def test_the_shortlist_at_once_equals_model_by_model_to_the_bit(category, upright):
    rng = np.random.default_rng(3)
    rot = random_rotation(rng)
    cads = [_cloud(category, s) for s in range(6)]
    query = (_cloud(category, 2, sample_seed=9) @ rot.T + [0.2, -0.1, 0.3]).astype(np.float32)
    up = rot @ UP if upright else None
    q_field = _field(query, 2 * VOXEL)
    frame, q_sub = principal_frame(query), spread_subsample(query, 256)
    cad_frames = [principal_frame(c) for c in cads]
    cad_subs = [spread_subsample(c, 256) for c in cads]
    fields = [_field(c) for c in cads]

    def one(i):
        if up is None:
            poses = principal_axes_poses(query, cads[i], frame, cad_frames[i])
        else:
            poses = yaw_poses(query, cads[i], up, UP_YAWS)
        return aligned_chamfer(q_sub, q_field, cad_subs[i], fields[i], *poses)

    rot_all, trans_all = shortlist_poses(query, frame, cad_frames, up, UP_YAWS)
    for i, cad in enumerate(cads):
        poses = principal_axes_poses(query, cad, frame, cad_frames[i])
        poses = poses if up is None else yaw_poses(query, cad, up, UP_YAWS)
        assert np.array_equal(rot_all[i], poses[0]) and np.array_equal(trans_all[i], poses[1])
    at_once = aligned_chamfers(q_sub, q_field, cad_subs, fields, rot_all, trans_all, BACKWARD_POSES)
    assert np.array_equal(at_once, [one(i) for i in range(len(cads))])


def test_the_reranker_keeps_its_distances_with_the_compiled_query_field():
    models = [Features(c, np.zeros((len(c), 1), np.float32), np.zeros(4, np.float32))
              for c in (_cloud("chair", s) for s in range(4))]  # fmt: skip
    query_xyz = _posed(_cloud("chair", 1, sample_seed=5), 4, keep_half=True)
    query = Features(query_xyz, np.zeros((len(query_xyz), 1), np.float32), np.zeros(4))
    fields = {id(m.xyz): _field(m.xyz) for m in models}
    reranker = ShapeReranker(RerankParams(4, 256, 0.5), lambda m: fields[id(m.xyz)])
    _, chamfer = reranker.rerank(query, models, np.ones(4))
    q_field = _field(query_xyz, 2 * VOXEL)
    frame, q_sub = principal_frame(query_xyz), spread_subsample(query_xyz, 256)
    expected = [
        aligned_chamfer(
            q_sub,
            q_field,
            spread_subsample(m.xyz, 256),
            fields[id(m.xyz)],
            *principal_axes_poses(query_xyz, m.xyz, frame),
        )  # fmt: skip
        for m in models
    ]
    assert np.array_equal(chamfer, expected)
