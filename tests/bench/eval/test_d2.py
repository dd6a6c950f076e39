import numpy as np
import pytest

from bench.eval.d2 import D2_BINS, D2_PAIRS, D2Category, d2_histogram, l1
from service.geometry.rigid import random_rotation


def cloud(seed: int, size=(1.0, 0.6, 0.4), n: int = 3_000) -> np.ndarray:
    """Points of a box of the given size, float32."""
    return (np.random.default_rng(seed).uniform(-0.5, 0.5, size=(n, 3)) * size).astype(np.float32)


def test_d2_is_a_normalised_histogram_on_the_given_bins():
    h = d2_histogram(cloud(0), max_distance=1.3)
    assert h.shape == (D2_BINS,)
    assert h.sum() == pytest.approx(1.0)
    assert np.all(h >= 0)
    # Distances beyond max_distance count in the last bin, so the histogram still sums to 1.
    short = d2_histogram(cloud(0), max_distance=0.2)
    assert short.sum() == pytest.approx(1.0) and short[-1] > 0.5


def test_d2_is_invariant_to_a_rotation_and_a_translation():
    xyz, rng = cloud(1), np.random.default_rng(2)
    moved = (xyz.astype(np.float64) @ random_rotation(rng).T + rng.uniform(-5, 5, 3)).astype(
        np.float32
    )
    h, h_moved = d2_histogram(xyz, 1.3), d2_histogram(moved, 1.3)
    # The same pairs of the same points: equal distances up to float rounding, so the same bins
    # (at most a pair on a bin edge could move).
    np.testing.assert_allclose(h_moved, h, atol=1.0 / D2_PAIRS)
    assert l1(h, h_moved[None])[0] <= 2.0 / D2_PAIRS


def test_d2_ranks_an_exact_copy_of_a_database_shape_first():
    sizes = [(1.0, 0.6, 0.4), (0.5, 0.5, 0.5), (1.0, 1.0, 0.1), (0.8, 0.7, 0.6), (1.2, 0.3, 0.3)]
    clouds = [cloud(10 + i, size) for i, size in enumerate(sizes)]
    db = D2Category.build([f"m{i}" for i in range(len(clouds))], clouds)
    rng = np.random.default_rng(3)
    for i, xyz in enumerate(clouds):
        posed = xyz.astype(np.float64) @ random_rotation(rng).T + rng.uniform(-1, 1, 3)
        ranked = db.rank(posed)
        assert ranked[0] == f"m{i}"
        assert sorted(ranked) == sorted(db.cad_ids)


def test_d2_rejects_a_cloud_without_pairs():
    with pytest.raises(ValueError, match="two points"):
        d2_histogram(np.zeros((1, 3)), 1.0)
