"""Table tops and bases in metres: y up, floor at y = 0, top centred over the origin.

Bases are built from parts centred on the origin's vertical axis or placed at (+-x, +-z), with
round sections of 4k sides, so each table has exactly the symmetry its top allows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mesh import Mesh
from .primitives import box, cylinder


@dataclass(frozen=True)
class Top:
    """Table top in metres; ``kind`` is "rect", "square" or "round" (length = width = diameter)."""

    kind: str
    height: float  # of the upper surface above the floor
    thickness: float
    length: float  # along x
    width: float  # along z

    @property
    def bottom(self) -> float:
        return self.height - self.thickness


def top_mesh(top: Top) -> Mesh:
    """The top slab: a box, or a 48-sided disc."""
    if top.kind == "round":
        return cylinder((0, top.bottom, 0), (0, top.height, 0), top.length / 2, segments=48)
    return box((0, top.height - top.thickness / 2, 0), (top.length, top.thickness, top.width))


def _leg(rng: np.random.Generator, width: float):
    """Leg factory ``(x, z, y_top) -> Mesh``: square or round, maybe tapered toward the floor."""
    taper = rng.uniform(0.6, 1.0)
    if rng.random() < 0.5:
        r = width / np.sqrt(2.0)  # 4-sided frustum turned 45 degrees: square section
        return lambda x, z, y: cylinder(
            (x, 0, z), (x, y, z), r * taper, r, segments=4, phase=np.pi / 4
        )
    return lambda x, z, y: cylinder((x, 0, z), (x, y, z), width / 2 * taper, width / 2, segments=16)


def four_leg(rng: np.random.Generator, top: Top) -> list[Mesh]:
    """Four vertical legs, an optional apron under the top and an optional low shelf."""
    w = rng.uniform(0.035, 0.065)
    if top.kind == "round":  # legs on the diagonals, so a round top keeps its quarter turns
        x = z = top.length / 2 * rng.uniform(0.5, 0.7) / np.sqrt(2.0)
    else:
        inset = rng.uniform(0.03, 0.12) + w / 2
        x, z = top.length / 2 - inset, top.width / 2 - inset
        if top.kind == "square":
            z = x
    leg = _leg(rng, w)
    parts = [leg(sx * x, sz * z, top.bottom) for sx in (1, -1) for sz in (1, -1)]
    if rng.random() < 0.6:
        h, t = rng.uniform(0.06, 0.12), rng.uniform(0.018, 0.025)
        y = top.bottom - h / 2
        for s in (1, -1):
            parts += [box((0, y, s * z), (2 * x, h, t)), box((s * x, y, 0), (t, h, 2 * z))]
    if top.height < 0.66 and rng.random() < 0.4:  # low tables often carry a shelf
        y = top.height * rng.uniform(0.1, 0.25)
        parts.append(box((0, y, 0), (2 * x + w, rng.uniform(0.015, 0.03), 2 * z + w)))
    return parts


def _column(rng: np.random.Generator, top: Top, y0: float, square: bool) -> list[Mesh]:
    """Central column from y0 up to the top, with a collar plate under the top."""
    r = rng.uniform(0.04, 0.08)
    r0 = r * rng.uniform(0.8, 1.3)
    collar_h = rng.uniform(0.015, 0.03)
    y1 = top.bottom - collar_h
    if square:
        col = cylinder((0, y0, 0), (0, y1, 0), r0, r, segments=4, phase=np.pi / 4)
    else:
        col = cylinder((0, y0, 0), (0, y1, 0), r0, r, segments=24)
    collar = cylinder((0, y1, 0), (0, top.bottom, 0), r * rng.uniform(2.0, 3.0), segments=24)
    return [col, collar]


def pedestal_disc(rng: np.random.Generator, top: Top) -> list[Mesh]:
    """Round column on a floor disc (continuous symmetry under a round top)."""
    t = rng.uniform(0.02, 0.04)
    disc = cylinder((0, 0, 0), (0, t, 0), top.length / 2 * rng.uniform(0.45, 0.7), segments=48)
    return [disc, *_column(rng, top, t, square=False)]


def pedestal_cross(rng: np.random.Generator, top: Top) -> list[Mesh]:
    """Column on four feet along +-x and +-z, each ending in a floor pad."""
    arm_len = top.length / 2 * rng.uniform(0.5, 0.75)
    h, w, pad = rng.uniform(0.04, 0.07), rng.uniform(0.05, 0.08), rng.uniform(0.01, 0.02)
    parts = _column(rng, top, pad + h, square=rng.random() < 0.5)
    for s in (1, -1):
        parts.append(box((s * arm_len / 2, pad + h / 2, 0), (arm_len, h, w)))
        parts.append(box((0, pad + h / 2, s * arm_len / 2), (w, h, arm_len)))
        parts.append(box((s * (arm_len - w / 2), pad / 2, 0), (w, pad, w)))
        parts.append(box((0, pad / 2, s * (arm_len - w / 2)), (w, pad, w)))
    return parts


def trestle(rng: np.random.Generator, top: Top) -> list[Mesh]:
    """Two end panels on feet near +-x, a cleat under the top each, and a stretcher beam."""
    x = top.length / 2 - rng.uniform(0.08, 0.2)
    pt = rng.uniform(0.04, 0.08)
    foot_h, cleat_h = rng.uniform(0.03, 0.06), rng.uniform(0.03, 0.05)
    panel_w = top.width * rng.uniform(0.5, 0.8)
    y0, y1 = foot_h, top.bottom - cleat_h
    parts = []
    for s in (1, -1):
        parts.append(box((s * x, foot_h / 2, 0), (pt * 2, foot_h, top.width * 0.85)))
        parts.append(box((s * x, (y0 + y1) / 2, 0), (pt, y1 - y0, panel_w)))
        parts.append(box((s * x, y1 + cleat_h / 2, 0), (pt * 1.5, cleat_h, top.width * 0.85)))
    beam_y = top.height * rng.uniform(0.25, 0.5)
    parts.append(box((0, beam_y, 0), (2 * x, rng.uniform(0.05, 0.1), rng.uniform(0.03, 0.05))))
    return parts


BASES = {
    "four_leg": four_leg,
    "pedestal_disc": pedestal_disc,
    "pedestal_cross": pedestal_cross,
    "trestle": trestle,
}
