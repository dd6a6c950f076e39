"""Kernel maps against a brute-force reference, and the voxel-order invariant."""

import numpy as np
import pytest

from service.features.kernel_maps import (
    LEVELS,
    MAP_NAMES,
    OFFSETS,
    GridTooLarge,
    build_kernel_maps,
    voxelise,
)
from service.pointcloud.voxels import voxel_downsample


def _reference(coords, batch):
    """Dict-and-loop version of build_kernel_maps: levels as sorted (b, x, y, z) tuples."""
    levels = [sorted({(b, *c) for b, c in zip(batch.tolist(), coords.tolist(), strict=True)})]
    for _ in range(LEVELS - 1):
        levels.append(sorted({(b, x // 2, y // 2, z // 2) for b, x, y, z in levels[-1]}))
    rows = [{v: i for i, v in enumerate(level)} for level in levels]
    maps = {}
    for lv, level in enumerate(levels):
        s = 2**lv
        maps[f"sub_s{s}"] = [
            [rows[lv].get((b, x + dx, y + dy, z + dz), len(level)) for dx, dy, dz in OFFSETS]
            for b, x, y, z in level
        ]
    for lv in range(LEVELS - 1):
        s, fine, coarse = 2**lv, levels[lv], levels[lv + 1]
        maps[f"down_s{s}_s{2 * s}"] = [
            [
                rows[lv].get((b, 2 * x + dx, 2 * y + dy, 2 * z + dz), len(fine))
                for dx, dy, dz in OFFSETS
            ]
            for b, x, y, z in coarse
        ]
        up = []
        for b, x, y, z in fine:
            row = []
            for d in OFFSETS:
                q = np.array([x, y, z]) - d
                row.append(
                    rows[lv + 1].get((b, *(q // 2).tolist()), len(coarse))
                    if np.all(q % 2 == 0)
                    else len(coarse)
                )
            up.append(row)
        maps[f"up_s{2 * s}_s{s}"] = up
    return levels, maps


def _cloud(rng, n, spread, batches=1):
    coords = rng.integers(-spread, spread, size=(n, 3))
    batch = rng.integers(0, batches, size=n)
    keys = np.unique(np.column_stack([batch, coords]), axis=0)  # sorted (b, x, y, z) rows
    return keys[:, 1:], keys[:, 0]


@pytest.mark.parametrize(
    "n,spread,batches", [(1, 3, 1), (40, 4, 1), (300, 6, 1), (200, 5, 3), (500, 20, 2)]
)
def test_maps_match_the_brute_force_reference(n, spread, batches):
    coords, batch = _cloud(np.random.default_rng(n), n, spread, batches)
    km = build_kernel_maps(coords, batch)
    levels, ref = _reference(coords, batch)
    for lv, level in enumerate(levels):
        expected = np.array(level, dtype=np.int64).reshape(-1, 4)
        np.testing.assert_array_equal(np.column_stack([km.batch[lv], km.coords[lv]]), expected)
    assert tuple(km.maps) == MAP_NAMES
    for name in MAP_NAMES:
        assert km.maps[name].dtype == np.int64 and km.maps[name].flags.c_contiguous
        np.testing.assert_array_equal(km.maps[name], np.array(ref[name]).reshape(-1, 27), name)


def test_neighbours_never_cross_clouds():
    coords, _ = _cloud(np.random.default_rng(0), 100, 3)
    both = build_kernel_maps(np.vstack([coords, coords]), np.repeat([0, 1], len(coords)))
    alone = build_kernel_maps(coords)
    for name in MAP_NAMES:
        level = int(name.split("_")[1][1:]).bit_length() - 1  # the input level of the map
        n_in = alone.sizes[level]
        first = both.maps[name][: len(alone.maps[name])]
        np.testing.assert_array_equal(np.where(first == 2 * n_in, n_in, first), alone.maps[name])


def test_a_single_voxel_has_only_itself_as_neighbour():
    km = build_kernel_maps(np.array([[5, -3, 7]]))
    assert km.sizes == (1,) * LEVELS
    for name, kmap in km.maps.items():
        assert kmap.shape == (1, 27) and (kmap == 0).sum() == 1 and (kmap <= 1).all(), name
        if name.startswith("sub"):
            assert OFFSETS[kmap[0] == 0].tolist() == [[0, 0, 0]]
    # (5, -3, 7) is child (1, 1, 1) of (2, -2, 3): 2 * (2, -2, 3) + (1, 1, 1).
    assert OFFSETS[km.maps["down_s1_s2"][0] == 0].tolist() == [[1, 1, 1]]


def test_voxels_are_in_sorted_key_order_and_hold_their_points():
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(3000, 3)).astype(np.float32) * 0.3
    v = voxelise(xyz, 0.03)
    assert np.all(np.diff(v.coords[:, 0]) >= 0)
    keys = [tuple(c) for c in v.coords.tolist()]
    assert keys == sorted(set(keys))
    np.testing.assert_array_equal(v.coords[v.inverse], np.floor(xyz.astype(np.float64) / 0.03))
    # The same voxels, order and means as the service's voxel grid.
    np.testing.assert_allclose(v.means, voxel_downsample(xyz, 0.03), atol=1e-6)
    shuffled = voxelise(xyz[rng.permutation(len(xyz))], 0.03)
    np.testing.assert_array_equal(shuffled.coords, v.coords)
    np.testing.assert_allclose(shuffled.means, v.means, atol=1e-6)


def test_batched_voxels_keep_clouds_apart():
    xyz = np.zeros((4, 3))
    v = voxelise(xyz, 0.1, batch=np.array([1, 0, 1, 0]))
    np.testing.assert_array_equal(v.batch, [0, 1])
    np.testing.assert_array_equal(v.inverse, [1, 0, 1, 0])


def test_refusals():
    with pytest.raises(GridTooLarge, match="too many to hash"):
        voxelise(np.array([[0.0, 0, 0], [1e6, 1e6, 1e6]]), 0.001)
    with pytest.raises(ValueError, match="sorted order"):
        build_kernel_maps(np.array([[1, 0, 0], [0, 0, 0]]))
    with pytest.raises(ValueError, match="NaN"):
        voxelise(np.array([[np.nan, 0, 0]]), 0.1)
    with pytest.raises(ValueError, match="voxel_size"):
        voxelise(np.zeros((2, 3)), 0.0)
