"""The encoder's input features: invariant to pose, one row per voxel, defined everywhere."""

import numpy as np
import pytest

from model.shapes import generate
from service.features.invariants import (
    KINDS,
    RADII_VOXELS,
    channels,
    input_feature_parts,
    input_features,
)
from service.features.kernel_maps import voxelise
from service.geometry.rigid import random_rotation

VOXEL = 0.03


def _means(xyz):
    return voxelise(xyz, VOXEL).means


@pytest.mark.parametrize("category,seed", [("chair", 0), ("table", 3)])
def test_invariant_features_do_not_change_with_the_pose(category, seed):
    means = _means(generate(category, seed).sample(5000)).astype(np.float64)
    rotation = random_rotation(np.random.default_rng(seed))
    before = input_features("invariant", means, VOXEL)
    after = input_features("invariant", means @ rotation.T + [3.0, -2.0, 0.5], VOXEL)
    assert before.shape == (len(means), KINDS["invariant"]) and before.dtype == np.float32
    np.testing.assert_allclose(after, before, atol=1e-4)


def _by_definition(means: np.ndarray) -> np.ndarray:
    """The module docstring's features, voxel by voxel, from all pairwise distances."""
    centred = means - means.mean(axis=0)
    dist = np.linalg.norm(centred[:, None] - centred[None], axis=-1)
    rows = []
    for x, near in zip(centred, dist, strict=True):
        row, normal = [], None
        for radius in RADII_VOXELS:
            hood = centred[near <= radius * VOXEL]  # the voxel itself included
            mean = hood.mean(axis=0)
            values, vectors = np.linalg.eigh(np.cov(hood.T, bias=True))
            l3, l2, l1 = np.maximum(values, 0.0)
            normal = vectors[:, 0] if normal is None else normal
            fill = len(hood) / (np.pi * radius**2)
            row += [(l1 - l2) / l1, (l2 - l3) / l1, l3 / l1]
            row += [np.linalg.norm(mean - x) / (radius * VOXEL), fill]
        rms = np.sqrt(np.mean(np.sum(centred**2, axis=1)))
        radial = x / np.linalg.norm(x)
        rows.append([1.0, *row, np.linalg.norm(x) / rms, abs(normal @ radial)])
    return np.array(rows)


def test_invariant_features_are_their_definitions_voxel_by_voxel():
    means = _means(generate("table", 5).sample(3000)).astype(np.float64)
    ours = input_features("invariant", means, VOXEL)
    expected = _by_definition(means)
    # The normal's sign is arbitrary, and so is its direction where the two smallest
    # eigenvalues are (nearly) equal: compare |n . radial| only where the normal is defined.
    first = RADII_VOXELS[0] * VOXEL
    centred = means - means.mean(axis=0)
    defined = np.ones(len(means), bool)
    for v, x in enumerate(centred):
        hood = centred[np.linalg.norm(centred - x, axis=1) <= first]
        l3, l2, _ = np.linalg.eigvalsh(np.cov(hood.T, bias=True))
        defined[v] = l2 - l3 > 1e-3 * max(l2, 1e-12)
    assert defined.mean() > 0.5
    np.testing.assert_allclose(ours[:, :-1], expected[:, :-1], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ours[defined, -1], expected[defined, -1], atol=1e-4)


def test_features_tell_flat_regions_from_edges_and_follow_the_voxel_order():
    # A flat square plate: its interior is planar, its rim is offset from its neighbourhood.
    grid = np.stack(np.meshgrid(np.arange(30), np.arange(30), indexing="ij"), -1).reshape(-1, 2)
    plate = np.column_stack([grid * VOXEL, np.zeros(len(grid))])
    f = input_features("invariant", plate, VOXEL)
    interior = np.all((grid >= 6) & (grid < 24), axis=1)
    planarity, scattering, offset = f[:, 2], f[:, 3], f[:, 4]
    assert planarity[interior].min() > 0.95 and scattering.max() < 1e-6
    assert offset[~interior].mean() > 5 * offset[interior].mean()
    # Rows follow the input rows: a permutation of the voxels permutes the features.
    order = np.random.default_rng(0).permutation(len(plate))
    np.testing.assert_allclose(
        input_features("invariant", plate[order], VOXEL), f[order], atol=1e-5
    )


def test_ones_are_fcgf_constant_input_and_tiny_clouds_stay_finite():
    means = _means(generate("chair", 1).sample(2000))
    np.testing.assert_array_equal(input_features("ones", means, VOXEL), np.ones((len(means), 1)))
    for cloud in (np.zeros((1, 3)), np.array([[0, 0, 0], [0.01, 0, 0]], float)):
        assert np.isfinite(input_features("invariant", cloud, VOXEL)).all()


def test_the_pieces_joined_in_any_order_of_running_are_the_features():
    # The encoder runs the pieces at once (service/workers.py): whichever finishes first,
    # join takes their results in the tasks' order.
    means = _means(generate("table", 2).sample(3000))
    whole = input_features("invariant", means, VOXEL)
    tasks, join = input_feature_parts("invariant", means, VOXEL)
    assert len(tasks) == len(RADII_VOXELS)
    done = [None] * len(tasks)
    for i in reversed(range(len(tasks))):
        done[i] = tasks[i]()
    np.testing.assert_array_equal(join(done), whole)
    tasks, join = input_feature_parts("ones", means, VOXEL)
    assert tasks == [] and join([]).shape == (len(means), 1)


def test_unknown_kind_is_refused_by_name():
    with pytest.raises(
        ValueError, match="unknown input features 'normals'; known: ones, invariant"
    ):
        channels("normals")


def _eigen(matrix: np.ndarray):
    from service.features.invariants import _sym3_eigen

    a, v = np.array(matrix, np.float64), np.empty((3, 3))
    smallest = _sym3_eigen(a, v)
    return np.diag(a).copy(), v, smallest


def test_the_compiled_jacobi_eigensolver_agrees_with_lapack():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(300, 3, 6)) * rng.uniform(0.01, 2.0, size=(300, 3, 1))
    covariances = list(x @ x.transpose(0, 2, 1))
    covariances += [np.diag([3.0, 1.0, 2.0]), np.zeros((3, 3)), np.eye(3) * 1e-9]
    covariances.append(np.outer([1.0, 2.0, 2.0], [1.0, 2.0, 2.0]))  # rank 1: a line
    for cov in covariances:
        values, vectors, smallest = _eigen(cov)
        want = np.linalg.eigvalsh(cov)
        scale = max(np.abs(want).max(), 1e-300)
        np.testing.assert_allclose(np.sort(values), want, atol=1e-13 * scale)
        assert values[smallest] == values.min()
        np.testing.assert_allclose(vectors.T @ vectors, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(cov @ vectors, vectors * values, atol=1e-12 * scale)
