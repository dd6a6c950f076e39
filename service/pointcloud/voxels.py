"""The voxel grid: one point per occupied voxel, the grid the feature extractors run on."""

from __future__ import annotations

import numpy as np


def voxel_downsample(xyz: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point per occupied voxel of edge `voxel_size` (xyz units): the mean of its points.

    xyz: (N, 3) finite. Returns (M, 3) float32, M = occupied voxels, ordered by integer voxel
    coordinates (x, then y, then z), so the output is deterministic.
    """
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0; got {voxel_size}")
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"xyz must be (N, 3); got shape {pts.shape}")
    if len(pts) == 0:
        return np.empty((0, 3), dtype=np.float32)
    if not np.isfinite(pts).all():
        raise ValueError("xyz contains NaN or infinite values")
    inverse = _voxel_inverse(np.floor(pts / voxel_size).astype(np.int64))
    counts = np.bincount(inverse)
    sums = np.stack([np.bincount(inverse, weights=pts[:, d]) for d in range(3)], axis=1)
    return (sums / counts[:, None]).astype(np.float32)


def _voxel_inverse(keys: np.ndarray) -> np.ndarray:
    """For each row of integer voxel coords (N, 3), the rank of its voxel in sorted order."""
    keys = keys - keys.min(axis=0)
    extent = keys.max(axis=0) + 1
    if float(extent[0]) * float(extent[1]) * float(extent[2]) < 2**62:
        # One int64 per voxel, lexicographic like the rows: much faster than unique(axis=0).
        flat = (keys[:, 0] * extent[1] + keys[:, 1]) * extent[2] + keys[:, 2]
        return np.unique(flat, return_inverse=True)[1].reshape(-1)
    return np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1)
