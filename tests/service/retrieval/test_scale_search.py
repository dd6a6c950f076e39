"""The re-ranking's search over scales: it finds a model's size in a full and in a partial view,
and its distances are in the query's units."""

import numpy as np
import pytest

from model.shapes import generate
from service.features.base import Features
from service.geometry.distance import DistanceField, NearestPoint
from service.geometry.rigid import random_rotation
from service.pointcloud.views import partial_view
from service.pointcloud.voxels import voxel_downsample
from service.retrieval.rerank import RerankParams, ShapeReranker
from service.retrieval.scale_search import scale_grid

VOXEL, TRUNCATE = 0.03, 0.12


def _features(xyz):
    return Features(xyz, np.zeros((len(xyz), 1), np.float32), np.zeros(4, np.float32))


def _reranker():
    fields = {}

    def field_of(model):
        key = id(model.local)
        if key not in fields:
            fields[key] = DistanceField(model.xyz, NearestPoint(model.xyz), VOXEL, TRUNCATE)
        return fields[key]

    return ShapeReranker(RerankParams(), field_of)


def test_the_grid_is_geometric_over_the_range():
    grid = scale_grid(0.5, 2.0)
    assert grid[0] == pytest.approx(0.5) and grid[-1] == pytest.approx(2.0)
    assert np.allclose(grid[1:] / grid[:-1], grid[1] / grid[0])
    assert scale_grid(1.2, 1.2).tolist() == [1.2]


@pytest.mark.parametrize("view", ["full", "partial"])
def test_the_scale_search_finds_the_size_of_a_full_and_a_partial_view(view):
    errors = []
    for seed in range(4):
        for size in (0.6, 1.0, 1.5):
            rng = np.random.default_rng(seed)
            model = generate("chair", seed).sample(4000, seed=0)
            seen = model if view == "full" else partial_view(model, rng, 0.005, 3000)
            query = size * seen @ random_rotation(rng).T + rng.uniform(-0.5, 0.5, 3)
            query = _features(voxel_downsample(query.astype(np.float32), VOXEL * size))
            cad = _features(voxel_downsample(model.astype(np.float32), VOXEL))
            grid = scale_grid(0.5, 2.0)
            _, chamfer, found = _reranker().rerank_scaled(query, [cad], [1.0], grid)
            errors.append(abs(found[0] / size - 1))
            assert 0 < chamfer[0] < 2 * TRUNCATE  # two truncated terms, query units
    # The grid is 19% apart: the parabola's refinement does most of the rest.
    assert np.median(errors) < 0.04 and max(errors) < 0.15


def test_a_model_is_not_shrunk_onto_the_visible_part():
    """On a partial view, the query -> model term in the query's units makes a model smaller
    than the view pay for the view's points it leaves uncovered."""
    rng = np.random.default_rng(2)
    model = generate("chair", 3).sample(4000, seed=0)
    view = partial_view(model, rng, 0.005, 3000).astype(np.float32)
    query, cad = _features(voxel_downsample(view, VOXEL)), _features(voxel_downsample(model, VOXEL))
    reranker = _reranker()
    at = {s: reranker.rerank_scaled(query, [cad], [1.0], np.array([s]))[1][0]
          for s in (0.6, 1.0)}  # fmt: skip
    assert at[1.0] < at[0.6]
