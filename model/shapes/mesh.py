"""Triangle meshes as plain numpy arrays: merging, mirroring, canonical pose, surface sampling.

Units are whatever the caller builds in (the generators use metres, then `canonical_pose`
rescales to a unit bounding-box diagonal).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Mesh:
    """One closed part or an assembly: ``vertices (V, 3)`` float64, ``faces (F, 3)`` int64."""

    vertices: np.ndarray
    faces: np.ndarray

    def transformed(self, rotation: np.ndarray, translation=(0.0, 0.0, 0.0)) -> Mesh:
        """Rigid motion ``x -> R x + t`` of every vertex."""
        v = self.vertices @ np.asarray(rotation, dtype=np.float64).T + np.asarray(translation)
        return Mesh(v, self.faces)

    def mirrored_x(self) -> Mesh:
        """Mirror image across the plane x = 0."""
        v = self.vertices * np.array([-1.0, 1.0, 1.0])
        # A reflection flips orientation; reversing each triangle keeps the normals outward.
        return Mesh(v, self.faces[:, ::-1].copy())


def merge(meshes: Iterable[Mesh]) -> Mesh:
    """Concatenate parts into one mesh (no welding: parts stay separate closed surfaces)."""
    verts, faces, offset = [], [], 0
    for m in meshes:
        verts.append(m.vertices)
        faces.append(m.faces + offset)
        offset += len(m.vertices)
    if not verts:
        raise ValueError("merge() needs at least one mesh")
    return Mesh(np.concatenate(verts).astype(np.float64), np.concatenate(faces).astype(np.int64))


def canonical_pose(vertices: np.ndarray) -> np.ndarray:
    """Centre the bounding box of ``vertices (V, 3)`` at the origin and scale its diagonal to 1."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    diagonal = float(np.linalg.norm(hi - lo))
    if diagonal <= 0.0:
        raise ValueError("cannot normalise a mesh whose bounding box is a point")
    return (vertices - (lo + hi) / 2.0) / diagonal


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area of each triangle: ``vertices (V, 3)``, ``faces (F, 3)`` -> ``(F,)``."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n_points: int, rng: np.random.Generator
) -> np.ndarray:
    """Points uniform on the surface: ``(n_points, 3)`` float32.

    A triangle is picked with probability proportional to its area, then a point uniform in it
    via the square-root barycentric trick (``s = sqrt(u)`` undoes the density bias toward the
    apex that plain uniform barycentrics would have).
    """
    if n_points < 0:
        raise ValueError(f"n_points must be >= 0, got {n_points}")
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    areas = triangle_areas(vertices, faces) if len(faces) else np.zeros(0)
    total = float(areas.sum())
    if not total > 0.0:
        raise ValueError("cannot sample a mesh with zero total surface area")
    cdf = np.cumsum(areas)
    # searchsorted on the cumulative areas rather than rng.choice(p=...): no need for p to sum
    # to exactly 1 in floating point.
    tri = np.searchsorted(cdf, rng.random(n_points) * total, side="right")
    tri = np.minimum(tri, len(faces) - 1)
    s = np.sqrt(rng.random(n_points))[:, None]
    r = rng.random(n_points)[:, None]
    a, b, c = (vertices[faces[tri, i]] for i in range(3))
    return ((1.0 - s) * a + s * (1.0 - r) * b + s * r * c).astype(np.float32)
