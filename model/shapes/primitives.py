"""Closed convex primitives (boxes, frusta/cylinders) and the rotations used to place them."""

from __future__ import annotations

import numpy as np

from .mesh import Mesh

# The corners of the unit cube, bit 0 = x, bit 1 = y, bit 2 = z (0 = minus side).
_CUBE_SIGNS = np.array(
    [[(i & 1) * 2 - 1, (i >> 1 & 1) * 2 - 1, (i >> 2 & 1) * 2 - 1] for i in range(8)]
)
_CUBE_FACES = np.array(
    [[0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5], [0, 1, 5], [0, 5, 4],
     [2, 6, 7], [2, 7, 3], [0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6]]
)  # fmt: skip


def rot_x(angle: float) -> np.ndarray:
    """3x3 rotation by ``angle`` radians about +x (right-handed)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """3x3 rotation by ``angle`` radians about +y (right-handed: +z turns toward +x)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _orient_outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Flip triangles whose normal points inward. Valid because every primitive is convex."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    normals = np.cross(b - a, c - a)
    inward = np.einsum("ij,ij->i", normals, (a + b + c) / 3.0 - vertices.mean(axis=0)) < 0
    faces = faces.copy()
    faces[inward] = faces[inward][:, ::-1]
    return faces


def box(center, size, rotation: np.ndarray | None = None) -> Mesh:
    """Closed box (8 vertices, 12 triangles): ``center (3,)``, full edge lengths ``size (3,)``.

    ``rotation`` (3x3) turns the box about its own centre.
    """
    local = _CUBE_SIGNS * (np.asarray(size, dtype=np.float64) / 2.0)
    if rotation is not None:
        local = local @ np.asarray(rotation).T
    vertices = local + np.asarray(center, dtype=np.float64)
    return Mesh(vertices, _orient_outward(vertices, _CUBE_FACES.astype(np.int64)))


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to unit ``axis`` and to each other.

    A vertical axis gets u = +x exactly, so vertical rings are symmetric under the x/z mirrors
    and quarter turns about y that the tables and chairs rely on.
    """
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = helper - helper.dot(axis) * axis
    u /= np.linalg.norm(u)
    return u, np.cross(axis, u)


def cylinder(
    p0, p1, r0: float, r1: float | None = None, segments: int = 24, phase=0.0, level=False
) -> Mesh:
    """Closed frustum from ``p0 (3,)`` (radius ``r0``) to ``p1 (3,)`` (radius ``r1``, default r0).

    ``segments`` sides with capped ends; ``segments=4, phase=pi/4`` gives a square (tapered) leg.
    Keep ``segments`` a multiple of 4 where the part must survive quarter turns and mirrors.
    ``level=True`` keeps both end caps horizontal on a slanted axis (an oblique frustum), so a
    splayed leg stands flat on the floor and meets the seat flush.
    """
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    r1 = r0 if r1 is None else r1
    length = np.linalg.norm(p1 - p0)
    if length <= 0.0 or r0 <= 0.0 or r1 <= 0.0:
        raise ValueError("cylinder needs distinct end points and positive radii")
    u, v = _frame(np.array([0.0, 1.0, 0.0]) if level else (p1 - p0) / length)
    theta = phase + 2.0 * np.pi * np.arange(segments) / segments
    ring = np.cos(theta)[:, None] * u + np.sin(theta)[:, None] * v
    vertices = np.concatenate([p0 + r0 * ring, p1 + r1 * ring, [p0, p1]])
    k = np.arange(segments)
    k1 = (k + 1) % segments
    bottom, top = 2 * segments, 2 * segments + 1
    faces = np.concatenate(
        [
            np.stack([k, k1, segments + k1], axis=1),
            np.stack([k, segments + k1, segments + k], axis=1),
            np.stack([np.full(segments, bottom), k1, k], axis=1),
            np.stack([np.full(segments, top), segments + k, segments + k1], axis=1),
        ]
    ).astype(np.int64)
    return Mesh(vertices, _orient_outward(vertices, faces))


def pair_x(part: Mesh) -> list[Mesh]:
    """The part and its mirror image across x = 0: exact mirror symmetry by construction."""
    return [part, part.mirrored_x()]
