"""service.pointcloud.voxels: the voxel grid."""

import numpy as np
import pytest

from service.pointcloud.voxels import voxel_downsample

# --------------------------------------------------------------------------------------------
# voxel_downsample
# --------------------------------------------------------------------------------------------


def test_voxel_points_in_one_voxel_merge_to_their_mean():
    xyz = np.array([[0.1, 0.1, 0.1], [0.3, 0.2, 0.4], [1.5, 0.2, 0.2], [1.7, 0.4, 0.0]])
    out = voxel_downsample(xyz, 1.0)
    assert out.dtype == np.float32 and out.shape == (2, 3)
    np.testing.assert_allclose(out, [[0.2, 0.15, 0.25], [1.6, 0.3, 0.1]], atol=1e-6)


def test_voxel_count_equals_occupied_voxels_and_is_sorted(cloud):
    size = 0.5
    keys = np.floor(cloud / size).astype(np.int64)
    expected = np.unique(keys, axis=0)
    out = voxel_downsample(cloud, size)
    assert len(out) == len(expected)
    # Each output point is the mean of its voxel, so it stays in that voxel, in sorted order.
    np.testing.assert_array_equal(np.floor(out.astype(np.float64) / size), expected)


def test_voxel_is_deterministic_and_order_independent(cloud):
    out = voxel_downsample(cloud, 0.3)
    np.testing.assert_array_equal(out, voxel_downsample(cloud, 0.3))
    shuffled = cloud[np.random.default_rng(1).permutation(len(cloud))]
    np.testing.assert_allclose(voxel_downsample(shuffled, 0.3), out, atol=1e-6)


def test_voxel_huge_extent_falls_back_to_row_unique():
    xyz = np.array([[0.0, 0, 0], [1e5, 1e5, 1e5], [1.5e-6, 0, 0]])
    out = voxel_downsample(xyz, 1e-6)  # extent 1e11 per axis: no single-int64 key
    np.testing.assert_allclose(out, [[0, 0, 0], [1.5e-6, 0, 0], [1e5, 1e5, 1e5]])


@pytest.mark.parametrize("size", [0, -1.0, float("nan")])
def test_voxel_rejects_bad_size(cloud, size):
    with pytest.raises(ValueError, match="voxel_size must be > 0"):
        voxel_downsample(cloud, size)


def test_voxel_empty_and_bad_shape():
    assert voxel_downsample(np.empty((0, 3)), 0.1).shape == (0, 3)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        voxel_downsample(np.zeros((4, 2)), 0.1)
