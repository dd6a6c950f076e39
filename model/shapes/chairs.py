"""Procedural chairs: a base style, a seat, a back and optional arms, mirror-symmetric in x."""

from __future__ import annotations

import numpy as np

from .chair_legs import BASES
from .chair_parts import arms, back, sample_seat, seat_mesh
from .mesh import merge
from .shape import X_MIRROR, Shape, Symmetry, make_shape

CHAIR_STYLES = tuple(BASES)
_STYLE_P = {
    "four_leg": 0.35,
    "splayed": 0.2,
    "pedestal_star": 0.15,
    "pedestal_disc": 0.1,
    "sled": 0.2,
}
# Chance of a round seat per base style: tulip chairs and stools are usually round.
_ROUND_P = {
    "four_leg": 0.15,
    "splayed": 0.35,
    "pedestal_star": 0.0,
    "pedestal_disc": 0.7,
    "sled": 0.0,
}
_ARMS_P = {
    "four_leg": 0.3,
    "splayed": 0.15,
    "pedestal_star": 0.6,
    "pedestal_disc": 0.0,
    "sled": 0.3,
}
_BACK_KINDS = ("panel", "slats", "ladder")

# Every chair part is x-symmetric (or mirrored), and chairs have a front and a back.
CHAIR_SYMMETRY = Symmetry(mirror_normals=(X_MIRROR,), rotation_order=1)


def generate_chair(seed: int) -> Shape:
    """A chair in canonical pose (y up, seat front toward +z, bbox diagonal 1), from ``seed``."""
    # Keyed by category too, so chair k and table k do not draw the same random stream.
    rng = np.random.default_rng([seed, 0])
    style = CHAIR_STYLES[rng.choice(len(CHAIR_STYLES), p=[_STYLE_P[s] for s in CHAIR_STYLES])]
    office = style == "pedestal_star"
    seat = sample_seat(rng, round_seat=rng.random() < _ROUND_P[style], cushion=office)
    kind = "panel" if office else _BACK_KINDS[rng.choice(3, p=[0.5, 0.25, 0.25])]
    parts = [seat_mesh(seat), *BASES[style](rng, seat)]
    parts += back(rng, seat, kind, tall=office or rng.random() < 0.5)
    if not seat.round and rng.random() < _ARMS_P[style]:
        parts += arms(rng, seat)
    return make_shape("chair", seed, style, merge(parts), CHAIR_SYMMETRY)
