"""Per-voxel input features for the encoder: FCGF's constant, or rotation-invariant geometry.

FCGF feeds a constant 1 per occupied voxel and lets the network learn everything, rotation
invariance included, from heavy SO(3) augmentation. That takes GPU-scale training. On a 2-core
CPU budget we start the network from features that are already invariant to rotation and
translation, so it learns to combine them with context rather than to undo the pose:

    per radius r in RADII_VOXELS (voxel units), over the voxel means within r:
        linearity, planarity, scattering   covariance eigenvalue ratios (l1 >= l2 >= l3)
        offset                             |neighbourhood mean - voxel| / r (edges, corners)
        fill                               neighbours / (pi r^2 / voxel^2), a surface's share
    radial       |voxel - cloud centroid| / RMS radius of the cloud
    normal_dot   |normal (smallest eigenvector at the first radius) . radial direction|
    plus the constant 1.

Every feature is a function of distances and of dot products between displacement vectors, so
it does not change when the cloud is rotated or translated (a test checks this). The 3x3x3
kernels of the network are not rotation invariant, so its output is only approximately so;
training with random rotations does the rest. The same function runs in training
(model/train/batch.py) and in serving (learned.py), on the voxel means the kernel maps use.
"""

from __future__ import annotations

import numpy as np

from service.cellgrid import CellGrid

RADII_VOXELS = (2.5, 5.0)
KINDS = {"ones": 1, "invariant": 1 + 5 * len(RADII_VOXELS) + 2}


def channels(kind: str) -> int:
    """How many input channels the features of `kind` have."""
    if kind not in KINDS:
        raise ValueError(f"unknown input features {kind!r}; known: {', '.join(KINDS)}")
    return KINDS[kind]


def input_features(kind: str, means: np.ndarray, voxel_size: float) -> np.ndarray:
    """(M, channels(kind)) float32 features of the voxels whose means (M, 3) are given."""
    channels(kind)
    ones = np.ones((len(means), 1), np.float32)
    if kind == "ones":
        return ones
    return np.concatenate([ones, invariant_features(means, voxel_size)], axis=1)


def invariant_features(means: np.ndarray, voxel_size: float) -> np.ndarray:
    """(M, KINDS['invariant'] - 1) float32 rotation- and translation-invariant features."""
    xyz = np.asarray(means, np.float64)
    m = len(xyz)
    # Per voxel, the sums over its neighbours of 1, x and the 6 distinct entries of x x^T, in
    # one compiled pass over a cell grid per radius (service/cellgrid.py; with cKDTree's pair
    # search and sparse products over the pairs this function took a quarter longer). x is
    # centred on the cloud's centroid, so the raw moments lose no precision in float64:
    # coordinates are O(1), covariances O(r^2).
    centred = xyz - xyz.mean(axis=0)
    rows, cols = np.triu_indices(3)
    moments = np.column_stack([centred, centred[:, rows] * centred[:, cols], np.ones(m)])
    columns, normals = [], None
    for radius in RADII_VOXELS:
        r = radius * voxel_size
        # Neighbours by the distances between the voxels themselves, not between the centred
        # ones: centring rounds by the mean, whose rounding depends on the voxels' order.
        sums = CellGrid(xyz, r).neighbour_sums(moments)  # each voxel is its own neighbour
        count = sums[:, -1]
        mean = sums[:, :3] / count[:, None]
        second = np.empty((m, 3, 3))
        second[:, rows, cols] = sums[:, 3:9] / count[:, None]
        second[:, cols, rows] = second[:, rows, cols]
        cov = second - mean[:, :, None] * mean[:, None, :]
        if normals is None:  # the normals come from the first radius; the rest need no vectors
            eigval, eigvec = np.linalg.eigh(cov)  # ascending
            normals = eigvec[:, :, 0]
        else:
            eigval = np.linalg.eigvalsh(cov)  # half of eigh's time
        eigval = np.maximum(eigval, 0.0)
        l1 = np.maximum(eigval[:, 2], 1e-12)
        columns += [
            (eigval[:, 2] - eigval[:, 1]) / l1,
            (eigval[:, 1] - eigval[:, 0]) / l1,
            eigval[:, 0] / l1,
            np.linalg.norm(mean - centred, axis=1) / r,
            count / (np.pi * radius**2),
        ]
    dist = np.linalg.norm(centred, axis=1)
    rms = max(float(np.sqrt(np.mean(dist**2))), 1e-12)
    radial = centred / np.maximum(dist, 1e-12)[:, None]
    assert normals is not None  # RADII_VOXELS is not empty
    columns += [dist / rms, np.abs(np.einsum("ka,ka->k", normals, radial))]
    return np.stack(columns, axis=1).astype(np.float32)
