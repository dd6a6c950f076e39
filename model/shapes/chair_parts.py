"""Chair seat, back and arms, built in metres: y up, floor at y = 0, front toward +z.

Every part is either centred on x = 0 and mirror-symmetric itself, or built on the +x side and
mirrored with `pair_x`, so the whole chair is exactly symmetric about x = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mesh import Mesh
from .primitives import box, cylinder, pair_x, rot_x


@dataclass(frozen=True)
class Seat:
    """Seat dimensions in metres; a round seat has ``width == depth`` (the diameter)."""

    top: float  # height of the sitting surface above the floor
    thickness: float
    width: float  # along x
    depth: float  # along z
    round: bool

    @property
    def bottom(self) -> float:
        return self.top - self.thickness


def sample_seat(rng: np.random.Generator, round_seat: bool, cushion: bool) -> Seat:
    """Plausible seat: 0.42-0.50 m high, 0.40-0.56 m wide (round: 0.36-0.48 m across)."""
    top = rng.uniform(0.42, 0.50)
    thickness = rng.uniform(0.05, 0.09) if cushion else rng.uniform(0.02, 0.05)
    if round_seat:
        d = rng.uniform(0.36, 0.48)
        return Seat(top, thickness, d, d, True)
    return Seat(top, thickness, rng.uniform(0.42, 0.56), rng.uniform(0.40, 0.52), False)


def seat_mesh(seat: Seat) -> Mesh:
    """The seat slab: a box, or a 48-sided disc."""
    if seat.round:
        r = seat.width / 2.0
        return cylinder((0, seat.bottom, 0), (0, seat.top, 0), r, segments=48)
    return box((0, seat.top - seat.thickness / 2, 0), (seat.width, seat.thickness, seat.depth))


def _back_placement(seat: Seat, thickness: float) -> tuple[float, float]:
    """(z of the back's mid-plane, usable back width) at the rear edge of the seat."""
    if not seat.round:
        return -seat.depth / 2 + thickness / 2, seat.width
    r = seat.width / 2
    z = -0.8 * r
    # On a disc the back must fit the chord at its z, or its corners would hang in the air.
    return z, 2.0 * np.sqrt(r * r - z * z)


def back(rng: np.random.Generator, seat: Seat, kind: str, tall: bool) -> list[Mesh]:
    """Back of ``kind`` "panel", "slats" (vertical) or "ladder" (horizontal rails), tilted back."""
    height = rng.uniform(0.48, 0.68) if tall else rng.uniform(0.32, 0.48)
    thickness = rng.uniform(0.02, 0.045)
    z, usable = _back_placement(seat, thickness)
    width = usable * rng.uniform(0.8, 1.0)
    y0, y1 = seat.bottom, seat.top + height
    if kind == "panel":
        parts = [box((0, (y0 + y1) / 2, z), (width, y1 - y0, thickness))]
    else:
        parts = _framed_back(rng, kind, width, thickness, y0, y1, z, seat.top)
    # Lean the back by tilting about the seat's rear edge; a rotation about x keeps x-symmetry.
    tilt = rng.uniform(0.0, np.radians(14.0))
    pivot = np.array([0.0, seat.top, z])
    r = rot_x(-tilt)
    return [p.transformed(r, pivot - r @ pivot) for p in parts]


def _framed_back(rng, kind, width, thickness, y0, y1, z, seat_top) -> list[Mesh]:
    """Two posts, a top rail, and vertical slats or horizontal rails between them."""
    post = rng.uniform(0.025, 0.045)
    rail_h = rng.uniform(0.04, 0.09)
    x_post = width / 2 - post / 2
    parts = pair_x(box((x_post, (y0 + y1) / 2, z), (post, y1 - y0, thickness)))
    parts.append(box((0, y1 - rail_h / 2, z), (width, rail_h, thickness)))
    inner = x_post - post / 2  # half the clear width between the posts
    if kind == "slats":
        low = seat_top + rng.uniform(0.04, 0.12)
        parts.append(box((0, low + rail_h / 4, z), (2 * inner, rail_h / 2, thickness)))
        n = int(rng.integers(3, 7))
        slat_w = 2 * inner / (2 * n + 1)  # slats and gaps of equal width
        y_mid, y_len = (low + y1 - rail_h) / 2, y1 - rail_h - low
        for x in np.linspace(-inner + 1.5 * slat_w, inner - 1.5 * slat_w, n):
            parts.append(box((x, y_mid, z), (slat_w, y_len, thickness * 0.6)))
    else:
        n = int(rng.integers(2, 5))
        span = (y1 - seat_top) * rng.uniform(0.4, 0.7)
        for y in np.linspace(y1 - rail_h - span, y1 - 2 * rail_h, n):
            parts.append(box((0, y, z), (2 * inner, rail_h * 0.6, thickness * 0.8)))
    return parts


def arms(rng: np.random.Generator, seat: Seat) -> list[Mesh]:
    """Armrests on the seat's side edges, each on a front post (rectangular seats only)."""
    w = rng.uniform(0.04, 0.07)
    t = rng.uniform(0.025, 0.04)
    y = seat.top + rng.uniform(0.18, 0.26)
    z0, z1 = -seat.depth / 2, seat.depth / 2 - rng.uniform(0.0, 0.05)
    x = seat.width / 2 - w / 2
    rest = box((x, y, (z0 + z1) / 2), (w, t, z1 - z0))
    post_z = z1 - w / 2
    post = box((x, (seat.bottom + y) / 2, post_z), (w * 0.8, y - seat.bottom, w * 0.8))
    return pair_x(rest) + pair_x(post)
