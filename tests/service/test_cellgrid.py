import numpy as np
import pytest

from service.cellgrid import CellGrid


@pytest.mark.parametrize(
    "radius, far", [(0.075, False), (0.15, False), (0.04, False), (0.075, True)]
)
def test_neighbour_moments_are_the_sums_over_every_point_within_the_radius(radius, far):
    """Against all pairs by brute force. With two far points the cloud spans 200 radii per
    axis and more: its cells are capped (larger than the radius), each holding many points."""
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-0.5, 0.5, size=(700, 3))
    xyz[::7, 2] *= 0.01  # a dense flat part
    if far:
        xyz[:2] = [[-100.0, 0.0, 0.0], [100.0, 5.0, 0.0]]
    values = rng.normal(size=(len(xyz), 3))
    grid = CellGrid(xyz, radius)
    assert max(grid.shape) <= CellGrid.CELLS_PER_AXIS + 3
    assert (grid.cell > 2 * radius) == far
    within = ((xyz[:, None] - xyz[None]) ** 2).sum(-1) <= radius**2
    rows, cols = np.triu_indices(3)
    moments = np.column_stack([values, values[:, rows] * values[:, cols], np.ones(len(xyz))])
    sums = grid.neighbour_moments(values)
    np.testing.assert_allclose(sums, within @ moments, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(sums[:, 9], within.sum(1))
    assert sums[:, 9].min() >= 1 and sums[:, 9].max() > 3  # itself, and neighbours
    wrong = r"values must be \(N, 3\) like the points; got \(700, 4\)"
    with pytest.raises(ValueError, match=wrong):
        grid.neighbour_moments(np.ones((700, 4)))


def test_a_grid_refuses_what_it_cannot_hold():
    for radius in (0.0, -0.1, np.inf, np.nan):
        with pytest.raises(ValueError, match="the radius must be positive and finite"):
            CellGrid(np.zeros((3, 3)), radius)
    for xyz in (np.zeros((0, 3)), np.array([[0.0, np.inf, 0.0]])):
        with pytest.raises(ValueError, match="at least one point, all of them finite"):
            CellGrid(xyz, 0.1)
