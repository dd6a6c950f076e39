"""The generated shape record, its exact symmetry group, and OBJ export."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .mesh import Mesh, canonical_pose, sample_surface
from .primitives import rot_y

_D = float(np.sqrt(0.5))
X_MIRROR = (1.0, 0.0, 0.0)
Z_MIRROR = (0.0, 0.0, 1.0)
DIAGONAL_MIRRORS = ((_D, 0.0, _D), (_D, 0.0, -_D))


@dataclass(frozen=True)
class Symmetry:
    """Symmetries of a shape in its canonical pose (all through the origin, up = +y).

    ``mirror_normals``: unit normals n of mirror planes; x maps to x - 2 (x . n) n.
    ``rotation_order``: order of the rotation group about +y; 1 = none, 0 = continuous (then
    ``mirror_normals`` lists only representative planes: every vertical plane is one).
    """

    mirror_normals: tuple[tuple[float, float, float], ...]
    rotation_order: int


@dataclass(frozen=True, eq=False)
class Shape:
    """A generated CAD-like model in canonical pose: y up, bbox centred, bbox diagonal 1.

    ``vertices (V, 3)`` float64 and ``faces (F, 3)`` int64 (read-only arrays).
    """

    category: str
    seed: int
    style: str
    vertices: np.ndarray
    faces: np.ndarray
    symmetry: Symmetry

    def __post_init__(self) -> None:
        vertices = np.array(self.vertices, dtype=np.float64)
        faces = np.array(self.faces, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError("vertices must be (V, 3) and faces (F, 3)")
        vertices.setflags(write=False)
        faces.setflags(write=False)
        # Frozen dataclass: the private copies go in through object.__setattr__.
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)

    def sample(self, n_points: int, seed: int = 0) -> np.ndarray:
        """``(n_points, 3)`` float32 points uniform on the surface, deterministic in ``seed``."""
        return sample_surface(self.vertices, self.faces, n_points, np.random.default_rng(seed))

    def rotations_about_up(self) -> list[np.ndarray]:
        """3x3 rotations about +y mapping the shape onto itself, identity first.

        For continuous symmetry (``rotation_order == 0``) this is just ``[identity]``: every
        angle works, so callers that care must handle order 0 themselves.
        """
        order = max(self.symmetry.rotation_order, 1)
        return [rot_y(2.0 * np.pi * k / order) for k in range(order)]


def make_shape(category: str, seed: int, style: str, mesh: Mesh, symmetry: Symmetry) -> Shape:
    """Put an assembled mesh (metres, y up, floor at y = 0) into canonical pose."""
    return Shape(category, seed, style, canonical_pose(mesh.vertices), mesh.faces, symmetry)


def write_obj(shape: Shape, path: str | os.PathLike) -> None:
    """Write ``shape`` as Wavefront OBJ: ``v x y z`` lines, then 1-based ``f a b c`` lines."""
    lines = [f"# corsair {shape.category} seed={shape.seed} style={shape.style}"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in shape.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in shape.faces]
    with open(path, "w", encoding="ascii") as f:
        f.write("\n".join(lines) + "\n")
