"""Chair bases, from the floor (y = 0) up to the seat's underside, in metres.

Side parts are built at x > 0 and mirrored (`pair_x`); centred parts are symmetric themselves.
"""

from __future__ import annotations

import numpy as np

from .chair_parts import Seat
from .mesh import Mesh
from .primitives import box, cylinder, pair_x, rot_y


def _leg(rng: np.random.Generator, width: float):
    """A leg factory ``(p_floor, p_top) -> Mesh``: round or square, maybe tapered to the floor."""
    square = rng.random() < 0.5
    taper = rng.uniform(0.6, 1.0)
    if square:  # a 4-sided frustum turned 45 degrees has square sections of side ``width``
        r = width / np.sqrt(2.0)
        return lambda p0, p1: cylinder(p0, p1, r * taper, r, segments=4, phase=np.pi / 4)
    return lambda p0, p1: cylinder(p0, p1, width / 2 * taper, width / 2, segments=16)


def _corners(rng: np.random.Generator, seat: Seat, leg_w: float) -> tuple[float, float]:
    """(x, z) of the front-right leg under the seat; the others are its mirror images."""
    if seat.round:  # legs on the diagonals, inside the disc
        c = seat.width / 2 * rng.uniform(0.6, 0.72) / np.sqrt(2.0)
        return c, c
    inset = rng.uniform(0.0, 0.03) + leg_w / 2
    return seat.width / 2 - inset, seat.depth / 2 - inset


def four_leg(rng: np.random.Generator, seat: Seat) -> list[Mesh]:
    """Four vertical legs, optionally joined by side and front stretchers."""
    w = rng.uniform(0.025, 0.045)
    x, z = _corners(rng, seat, w)
    leg = _leg(rng, w)
    parts = pair_x(leg((x, 0, z), (x, seat.bottom, z))) + pair_x(
        leg((x, 0, -z), (x, seat.bottom, -z))
    )
    if rng.random() < 0.5:
        y, s = rng.uniform(0.1, 0.2), w * 0.6
        parts += pair_x(box((x, y, 0), (s, s, 2 * z)))
        parts.append(box((0, y + s, z), (2 * x, s, s)))
    return parts


def splayed(rng: np.random.Generator, seat: Seat) -> list[Mesh]:
    """Four round tapered legs leaning outward, as on mid-century and stool-like chairs."""
    w = rng.uniform(0.025, 0.045)
    x, z = _corners(rng, seat, w)
    x, z = x - rng.uniform(0.02, 0.05), z - rng.uniform(0.02, 0.05)
    out = seat.bottom * np.tan(rng.uniform(np.radians(4.0), np.radians(12.0)))
    taper = rng.uniform(0.5, 0.9)
    parts = []
    for sz in (1.0, -1.0):
        foot, top = (x + out, 0.0, sz * (z + out)), (x, seat.bottom, sz * z)
        parts += pair_x(cylinder(foot, top, w / 2 * taper, w / 2, segments=16, level=True))
    return parts


def _column(rng: np.random.Generator, y0: float, y1: float, flare: bool) -> Mesh:
    """Vertical round column from y0 to y1; ``flare`` widens it toward the floor (tulip base)."""
    r = rng.uniform(0.02, 0.035)
    r0 = r * rng.uniform(1.5, 3.0) if flare else r
    return cylinder((0, y0, 0), (0, y1, 0), r0, r, segments=24)


def pedestal_star(rng: np.random.Generator, seat: Seat) -> list[Mesh]:
    """Office-chair base: gas-lift column, seat mechanism, five arms on casters."""
    caster_h, arm_h = rng.uniform(0.04, 0.07), rng.uniform(0.025, 0.04)
    arm_len, arm_w = rng.uniform(0.26, 0.34), rng.uniform(0.035, 0.05)
    mech_h = rng.uniform(0.03, 0.06)
    mech = box((0, seat.bottom - mech_h / 2, 0), (rng.uniform(0.15, 0.25), mech_h, 0.2))
    y_arm = caster_h + arm_h / 2
    parts = [mech, _column(rng, caster_h, seat.bottom - mech_h, flare=False)]
    parts.append(cylinder((0, caster_h, 0), (0, caster_h + arm_h * 1.5, 0), 0.05, segments=24))
    cr = rng.uniform(0.018, 0.028)
    # Arm 0 points to the front (+z) and is symmetric itself; arms 1, 2 mirror onto 4, 3.
    for k in range(3):
        theta = np.pi / 2 + 2 * np.pi * k / 5
        d = np.array([np.cos(theta), 0.0, np.sin(theta)])
        arm = box(d * arm_len / 2 + [0, y_arm, 0], (arm_len, arm_h, arm_w), rotation=rot_y(-theta))
        c = d * (arm_len - cr)
        caster = cylinder(c, c + [0, caster_h, 0], cr, segments=16)
        parts += [arm, caster] if k == 0 else pair_x(arm) + pair_x(caster)
    return parts


def pedestal_disc(rng: np.random.Generator, seat: Seat) -> list[Mesh]:
    """Tulip-style base: a flat floor disc and a column that flares toward it."""
    t = rng.uniform(0.015, 0.035)
    disc = cylinder((0, 0, 0), (0, t, 0), rng.uniform(0.18, 0.26), segments=48)
    return [disc, _column(rng, t, seat.bottom, flare=True)]


def sled(rng: np.random.Generator, seat: Seat) -> list[Mesh]:
    """Tubular sled base: per side a floor runner, two uprights and a seat rail; one cross bar."""
    r = rng.uniform(0.01, 0.018)
    x = seat.width / 2 - rng.uniform(0.0, 0.04) - r
    half = seat.depth / 2 * rng.uniform(0.9, 1.1)
    zu = min(half, seat.depth / 2) - rng.uniform(0.02, 0.06)
    y_rail = seat.bottom - r
    side = [
        cylinder((x, r, -half), (x, r, half), r, segments=16),
        cylinder((x, 0, zu), (x, y_rail, zu), r, segments=16),
        cylinder((x, 0, -zu), (x, y_rail, -zu), r, segments=16),
        cylinder((x, y_rail, -zu), (x, y_rail, zu), r, segments=16),
    ]
    parts = [m for part in side for m in pair_x(part)]
    parts.append(cylinder((-x, y_rail, 0), (x, y_rail, 0), r, segments=16))
    return parts


BASES = {
    "four_leg": four_leg,
    "splayed": splayed,
    "pedestal_star": pedestal_star,
    "pedestal_disc": pedestal_disc,
    "sled": sled,
}
