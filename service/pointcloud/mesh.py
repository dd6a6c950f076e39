"""open3d's readers of point-cloud and mesh files, quiet and checked, and mesh sampling.

open3d is imported lazily, on the first read: it is slow to import, and a service that is only
sent arrays never needs it. Each reader raises ValueError when open3d read nothing.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np


@contextmanager
def open3d_quiet() -> Iterator[Any]:
    """open3d, imported lazily (it is slow to import), with its warnings off: we report errors."""
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        yield o3d


def read_o3d_cloud(path: Path, fmt: str) -> np.ndarray:
    """The points (N, 3) float64 of a .ply or .pcd point cloud, NaN and inf rows included."""
    with open3d_quiet() as o3d:
        # NaN/inf points are kept so that as_points reports them instead of silently dropping.
        cloud = o3d.io.read_point_cloud(
            str(path), format=fmt, remove_nan_points=False, remove_infinite_points=False
        )
    xyz = np.asarray(cloud.points, dtype=np.float64)
    if len(xyz) == 0:
        raise ValueError(f"no points could be read (not a valid .{fmt} point cloud)")
    return xyz


def read_o3d_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, triangles (F, 3) int64) of a mesh file."""
    with open3d_quiet() as o3d:
        mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.triangles, dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0:
        raise ValueError("the mesh has no vertices and no faces (not a valid mesh file)")
    return vertices, triangles


def sample_mesh(vertices: np.ndarray, triangles: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """`n` points (n, 3) float64 uniform on a triangle mesh's surface, reproducible per `seed`.

    vertices: (V, 3); triangles: (F, 3) vertex indices. Triangles are picked with probability
    proportional to area, then a point is drawn uniformly inside each (sqrt barycentric trick).
    ValueError for bad indices, non-finite vertices or a mesh of zero area.
    """
    corners = _triangle_corners(vertices, triangles)
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    cdf = np.cumsum(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1))
    if not cdf[-1] > 0:
        raise ValueError("the mesh has zero surface area (all faces are degenerate)")
    rng = np.random.default_rng(seed)
    # side="right" never lands on a zero-area face: its cdf step is empty.
    picked = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right")
    picked = np.minimum(picked, len(cdf) - 1)  # u * total can round up to total
    s, t = np.sqrt(rng.random(n))[:, None], rng.random(n)[:, None]
    return (1 - s) * a[picked] + s * (1 - t) * b[picked] + s * t * c[picked]


def _triangle_corners(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(F, 3 corners, 3 xyz) float64, after checking indices and coordinates."""
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if len(triangles) == 0:
        raise ValueError("the mesh has no faces")
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise ValueError(f"a face refers to a vertex outside 0..{len(vertices) - 1}")
    if not np.isfinite(vertices).all():
        raise ValueError("the mesh has NaN or infinite vertex coordinates")
    return vertices[triangles]
