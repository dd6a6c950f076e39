import numpy as np
import pytest
from scipy.spatial import cKDTree

from model.shapes import generate
from service.geometry.distance import BoundedNearest, ChamferScorer, NearestPoint
from service.geometry.rigid import random_rotation


def _poses(rng, n):
    rots = np.stack([random_rotation(rng) for _ in range(n)])
    return rots, rng.uniform(-0.05, 0.05, size=(n, 3))


def test_distance_field_ranks_poses_like_the_exact_truncated_scd():
    cad = generate("chair", 0).sample(2000, seed=0)
    scorer = ChamferScorer(cad)
    rng = np.random.default_rng(0)
    rots, trans = _poses(rng, 40)
    rots[0], trans[0] = np.eye(3), np.zeros(3)  # the right pose among random ones
    query = cad[rng.choice(len(cad), 256, replace=False)]
    cell, truncate = 0.03, 0.12
    coarse = scorer.field(cell, truncate).mean_distance(query, rots, trans)
    exact = np.array(
        [
            np.minimum(scorer.nearest(query, r, t)[0], truncate).mean()
            for r, t in zip(rots, trans, strict=True)
        ]
    )
    # A lookup is off by at most half a cell diagonal per point, so is the mean.
    assert np.abs(coarse - exact).max() <= 0.5 * np.sqrt(3) * cell + 1e-6
    assert np.argmin(coarse) == 0
    assert np.corrcoef(coarse, exact)[0, 1] > 0.95


@pytest.mark.parametrize("cell,truncate", [(0.03, 0.12), (0.06, 0.12), (0.03, 0.05), (0.07, 0.2)])
def test_every_grid_node_holds_its_truncated_distance_to_the_nearest_point(cell, truncate):
    # The field searches only the nodes near a point; the others must still be `truncate`,
    # and the searched ones the nearest distance, exactly as a search of every node gives.
    cad = generate("table", 3).sample(3000, seed=0) + np.float32(0.013)
    field = ChamferScorer(cad).field(cell, truncate)
    axes = [field.origin[i] + cell * np.arange(n) for i, n in enumerate(field.grid.shape)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    nearest, _ = cKDTree(cad).query(nodes, k=1)  # every node searched
    expected = np.minimum(nearest, truncate).astype(np.float16).reshape(field.grid.shape)
    np.testing.assert_array_equal(field.grid, expected)
    assert (field.grid == np.float16(truncate)).any() and (field.grid < truncate / 2).any()


def test_a_lookup_reads_the_grid_node_nearest_to_each_posed_point():
    """mean_distance by its definition: x' = R^T (x - p), the node at round((x' - origin) /
    cell), its float16 value, or `truncate` off the grid; points on every side of the grid."""
    cad = generate("chair", 4).sample(2000, seed=0)
    field = ChamferScorer(cad).field(0.03, 0.12)
    rng = np.random.default_rng(7)
    rots, trans = _poses(rng, 12)
    query = rng.uniform(-0.8, 0.8, size=(300, 3))  # many beyond the grid's box
    expected = []
    for r, t in zip(rots, trans, strict=True):
        ijk = np.rint(((query - t) @ r - field.origin) / field.cell).astype(int)
        inside = ((ijk >= 0) & (ijk < field.grid.shape)).all(axis=1)
        values = np.full(len(query), field.truncate)
        values[inside] = field.grid[tuple(ijk[inside].T)].astype(np.float64)
        expected.append(values.mean())
        assert 0 < inside.sum() < len(query)
    np.testing.assert_allclose(field.mean_distance(query, rots, trans), expected, rtol=1e-12)


def test_points_off_the_grid_count_as_the_truncation_distance():
    cad = generate("table", 1).sample(1000, seed=0)
    field = ChamferScorer(cad).field(0.03, 0.1)
    far = np.full((10, 3), 50.0)
    got = field.mean_distance(far, np.eye(3)[None], np.zeros((1, 3)))
    np.testing.assert_allclose(got, [0.1])


def test_the_field_is_built_once_per_setting():
    scorer = ChamferScorer(generate("chair", 2).sample(500, seed=0))
    a = scorer.field(0.03, 0.1)
    assert scorer.field(0.03, 0.1) is a and scorer.field(0.05, 0.1) is not a


def test_field_parameters_must_be_positive():
    scorer = ChamferScorer(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="cell and truncate must be positive"):
        scorer.field(0.0, 0.1)


def test_nearest_point_answers_as_scipys_kd_tree():
    # The scorer's search (pykdtree) must give cKDTree's answers: the nearest distance and
    # index, and past a bound distance inf and index N.
    rng = np.random.default_rng(4)
    cad = generate("chair", 4).sample(2500, seed=0).astype(np.float32)
    queries = np.concatenate([cad[:300] + rng.normal(0, 0.02, (300, 3)), rng.normal(0, 2, (50, 3))])
    search, reference = NearestPoint(cad), cKDTree(cad)
    for bound in (np.inf, 0.05):
        dist, idx = search.query(queries, bound)
        want_dist, want_idx = reference.query(queries, k=1, distance_upper_bound=bound)
        np.testing.assert_allclose(dist, want_dist, rtol=1e-12)
        np.testing.assert_array_equal(idx, want_idx)
    assert np.isinf(dist).sum() >= 50 and (idx[np.isinf(dist)] == len(cad)).all()


def test_nearest_point_refuses_points_that_are_not_finite():
    # As cKDTree did: a NaN pose must fail loudly, not come back with a garbage index.
    search = NearestPoint(generate("table", 2).sample(500, seed=0))
    for bad in (np.nan, np.inf):
        with pytest.raises(ValueError, match="must be finite"):
            search.query(np.array([[0.0, 0.0, 0.0], [bad, 0.0, 0.0]]))


@pytest.mark.parametrize("bound, scale", [(0.06, 1.0), (0.02, 1.0), (0.3, 1.0), (0.06, 40.0)])
def test_the_bounded_search_answers_as_the_kd_tree_within_its_bound(bound, scale):
    """The ICP steps' grid search: the nearest within the bound, else inf and index N, for
    points near the model, far from it and beyond the grid; and a model far larger than the
    bound (scale 40) gets larger cells, not millions of them."""
    rng = np.random.default_rng(5)
    cad = generate("table", 2).sample(3000, seed=0).astype(np.float32) * np.float32(scale)
    near = cad[:400] + rng.normal(0, bound, (400, 3))
    queries = np.concatenate([near, rng.normal(0, 2 * scale, (100, 3)), np.full((3, 3), 1e9)])
    grid = BoundedNearest(cad, bound)
    assert max(grid.shape) <= BoundedNearest.CELLS_PER_AXIS + 3
    dist, idx = grid.query(queries)
    want_dist, want_idx = NearestPoint(cad).query(queries, bound)
    np.testing.assert_allclose(dist, want_dist, rtol=1e-12)
    np.testing.assert_array_equal(idx, want_idx)
    assert np.isfinite(dist).sum() > 50 and np.isinf(dist).sum() > 50


def test_the_bounded_search_refuses_bad_bounds_and_points():
    cad = generate("chair", 1).sample(500, seed=0)
    for bound in (0.0, -1.0, np.inf, np.nan):
        with pytest.raises(ValueError, match="the bound must be positive and finite"):
            BoundedNearest(cad, bound)
    with pytest.raises(ValueError, match="must be finite"):
        BoundedNearest(cad, 0.05).query(np.array([[0.0, np.nan, 0.0]]))


def test_exact_distances_are_the_same_once_the_bounded_grid_exists():
    """After an ICP step has built its grid, an unbounded search reads the grid first and the
    KD-tree for the points beyond it: the same nearest points and distances."""
    rng = np.random.default_rng(6)
    cad = generate("chair", 5).sample(2000, seed=0).astype(np.float32)
    query = np.concatenate([cad[:300] + rng.normal(0, 0.02, (300, 3)), rng.normal(0, 1, (80, 3))])
    rot, trans = random_rotation(rng), rng.normal(0, 0.01, 3)
    fresh = ChamferScorer(cad)
    before = fresh.nearest(query, rot, trans)
    fresh.nearest(query, rot, trans, bound=0.06)  # as ICP does
    after = fresh.nearest(query, rot, trans)
    np.testing.assert_array_equal(after[1], before[1])
    np.testing.assert_allclose(after[0], before[0], rtol=1e-12)
    assert (before[0] > 0.06).sum() > 50 and (before[0] < 0.06).sum() > 100
