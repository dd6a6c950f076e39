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

from functools import partial

import numpy as np

from service.cellgrid import CellGrid
from service.jit import compiled

RADII_VOXELS = (2.5, 5.0)
KINDS = {"ones": 1, "invariant": 1 + 5 * len(RADII_VOXELS) + 2}


def channels(kind: str) -> int:
    """How many input channels the features of `kind` have."""
    if kind not in KINDS:
        raise ValueError(f"unknown input features {kind!r}; known: {', '.join(KINDS)}")
    return KINDS[kind]


def input_features(kind: str, means: np.ndarray, voxel_size: float) -> np.ndarray:
    """(M, channels(kind)) float32 features of the voxels whose means (M, 3) are given."""
    tasks, join = input_feature_parts(kind, means, voxel_size)
    return join([task() for task in tasks])


def input_feature_parts(kind: str, means: np.ndarray, voxel_size: float):
    """input_features in pieces that can run at once (the encoder runs them on the request's
    threads, service/workers.py): tasks, functions of nothing, longest first, and
    `join`, which makes the features from their results, in the tasks' order."""
    channels(kind)
    ones = np.ones((len(means), 1), np.float32)
    if kind == "ones":
        return [], lambda _: ones
    tasks, join = invariant_feature_parts(means, voxel_size)
    return tasks, lambda done: np.concatenate([ones, join(done)], axis=1)


def invariant_features(means: np.ndarray, voxel_size: float) -> np.ndarray:
    """(M, KINDS['invariant'] - 1) float32 rotation- and translation-invariant features."""
    tasks, join = invariant_feature_parts(means, voxel_size)
    return join([task() for task in tasks])


def invariant_feature_parts(means: np.ndarray, voxel_size: float):
    """invariant_features as one task per radius (the largest first: its neighbourhoods take
    longest) and the join of their results (input_feature_parts)."""
    xyz = np.asarray(means, np.float64)
    # Per voxel, the sums over its neighbours of 1, x and the 6 distinct entries of x x^T, in
    # one compiled pass over a cell grid per radius (service/cellgrid.py; with cKDTree's pair
    # search and sparse products over the pairs this function took a quarter longer). x is
    # centred on the cloud's centroid, so the raw moments lose no precision in float64:
    # coordinates are O(1), covariances O(r^2).
    centred = xyz - xyz.mean(axis=0)

    def one_radius(radius: float, want_normals: bool):
        r = radius * voxel_size
        # Neighbours by the distances between the voxels themselves, not between the centred
        # ones: centring rounds by the mean, whose rounding depends on the voxels' order.
        sums = CellGrid(xyz, r).neighbour_moments(centred)  # each voxel its own neighbour
        block = np.empty((len(xyz), 5))
        normals = np.empty((len(xyz), 3) if want_normals else (0, 3))
        neighbourhood_features(sums, centred, r, np.pi * radius**2, block, normals, want_normals)
        return block, normals

    # The normals come from the first radius; the rest need no vectors.
    order = sorted(range(len(RADII_VOXELS)), key=lambda i: -RADII_VOXELS[i])
    tasks = [partial(one_radius, RADII_VOXELS[i], i == 0) for i in order]

    def join(done: list) -> np.ndarray:
        by_radius = dict(zip(order, done, strict=True))
        columns = [col for i in range(len(RADII_VOXELS)) for col in by_radius[i][0].T]
        normals = by_radius[0][1]
        dist = np.linalg.norm(centred, axis=1)
        rms = max(float(np.sqrt(np.mean(dist**2))), 1e-12)
        radial = centred / np.maximum(dist, 1e-12)[:, None]
        columns += [dist / rms, np.abs(np.einsum("ka,ka->k", normals, radial))]
        return np.stack(columns, axis=1).astype(np.float32)

    return tasks, join


@compiled()
def _sym3_eigen(a, v):
    """Cyclic Jacobi on a symmetric 3x3 matrix a: on return its diagonal holds the
    eigenvalues, v's columns the eigenvectors; returns the index of the smallest."""
    for p in range(3):
        for q in range(3):
            v[p, q] = 1.0 if p == q else 0.0
    for _ in range(32):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        diag = a[0, 0] * a[0, 0] + a[1, 1] * a[1, 1] + a[2, 2] * a[2, 2]
        if not off > 1e-36 * diag:  # converged (or a zero or non-finite matrix)
            break
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq = a[p, q]
            if apq == 0.0:
                continue
            theta = (a[q, q] - a[p, p]) / (2.0 * apq)
            t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
            if theta < 0.0:
                t = -t
            c = 1.0 / np.sqrt(t * t + 1.0)
            s = t * c
            for k in range(3):  # columns p and q of a, then rows: a <- J^T a J
                akp, akq = a[k, p], a[k, q]
                a[k, p], a[k, q] = c * akp - s * akq, s * akp + c * akq
            for k in range(3):
                apk, aqk = a[p, k], a[q, k]
                a[p, k], a[q, k] = c * apk - s * aqk, s * apk + c * aqk
            a[p, q] = a[q, p] = 0.0
            for k in range(3):
                vkp, vkq = v[k, p], v[k, q]
                v[k, p], v[k, q] = c * vkp - s * vkq, s * vkp + c * vkq
    smallest = 0
    for k in (1, 2):
        if a[k, k] < a[smallest, smallest]:
            smallest = k
    return smallest


@compiled("void(f8[:, ::1], f8[:, ::1], f8, f8, f8[:, ::1], f8[:, ::1], b1)")
def neighbourhood_features(sums, centred, r, area, out, normals, want_normals):
    """One radius's five features of every voxel (into out (M, 5)) from its neighbourhood sums
    (M, 10: x, the 6 distinct entries of x x^T in triu order, 1), and with want_normals the
    eigenvector of the smallest eigenvalue (into normals (M, 3)).

    Compiled, with a 3x3 Jacobi eigensolver (_sym3_eigen): numpy's batched eigh calls LAPACK
    once per 3x3 matrix, and those calls were 40% of the encoder's input features. Jacobi's
    eigenvalues are as accurate (to rounding of the matrix norm, as LAPACK's); where the two
    smallest are equal (a line-like neighbourhood) the normal's direction is arbitrary with
    either solver."""
    a = np.empty((3, 3))
    v = np.empty((3, 3))
    for i in range(sums.shape[0]):
        count = sums[i, 9]
        mx, my, mz = sums[i, 0] / count, sums[i, 1] / count, sums[i, 2] / count
        # triu order of (x, y, z): xx, xy, xz, yy, yz, zz
        a[0, 0] = sums[i, 3] / count - mx * mx
        a[0, 1] = a[1, 0] = sums[i, 4] / count - mx * my
        a[0, 2] = a[2, 0] = sums[i, 5] / count - mx * mz
        a[1, 1] = sums[i, 6] / count - my * my
        a[1, 2] = a[2, 1] = sums[i, 7] / count - my * mz
        a[2, 2] = sums[i, 8] / count - mz * mz
        smallest = _sym3_eigen(a, v)
        e0, e1, e2 = a[0, 0], a[1, 1], a[2, 2]  # the eigenvalues, sorted here: l1 >= l2 >= l3
        if e0 < e1:
            e0, e1 = e1, e0
        if e1 < e2:
            e1, e2 = e2, e1
        if e0 < e1:
            e0, e1 = e1, e0
        l1, l2, l3 = max(e0, 0.0), max(e1, 0.0), max(e2, 0.0)
        top = max(l1, 1e-12)
        out[i, 0] = (l1 - l2) / top  # linearity
        out[i, 1] = (l2 - l3) / top  # planarity
        out[i, 2] = l3 / top  # scattering
        dx, dy, dz = mx - centred[i, 0], my - centred[i, 1], mz - centred[i, 2]
        out[i, 3] = np.sqrt(dx * dx + dy * dy + dz * dz) / r  # offset
        out[i, 4] = count / area  # fill
        if want_normals:
            for k in range(3):
                normals[i, k] = v[k, smallest]
