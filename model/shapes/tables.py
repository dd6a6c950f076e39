"""Procedural tables: coffee to dining height, rectangular, square or round tops."""

from __future__ import annotations

import numpy as np

from .mesh import merge
from .shape import DIAGONAL_MIRRORS, X_MIRROR, Z_MIRROR, Shape, Symmetry, make_shape
from .table_bases import BASES, Top, top_mesh

TABLE_STYLES = tuple(BASES)
_STYLE_P = {"four_leg": 0.45, "pedestal_disc": 0.15, "pedestal_cross": 0.15, "trestle": 0.25}
# Top kinds each base carries: pedestals need a compact top, trestles a long one.
_TOP_P = {
    "four_leg": {"rect": 0.55, "square": 0.25, "round": 0.2},
    "pedestal_disc": {"round": 0.65, "square": 0.35},
    "pedestal_cross": {"round": 0.65, "square": 0.35},
    "trestle": {"rect": 1.0},
}
# (height range, top extent range) in metres for coffee, side and dining tables.
_SIZES = (((0.35, 0.48), (0.6, 1.1)), ((0.5, 0.65), (0.4, 0.65)), ((0.7, 0.78), (0.8, 1.25)))

_TWO_MIRRORS = (X_MIRROR, Z_MIRROR)


def _choose(rng: np.random.Generator, probs: dict[str, float]) -> str:
    keys = tuple(probs)
    return keys[rng.choice(len(keys), p=[probs[k] for k in keys])]


def sample_top(rng: np.random.Generator, kind: str) -> Top:
    """Top of ``kind``; rectangular tops are 1.5-2.6x longer than wide, so never square."""
    heights, extents = _SIZES[rng.choice(3, p=[0.3, 0.2, 0.5])]
    height, extent = rng.uniform(*heights), rng.uniform(*extents)
    thickness = rng.uniform(0.025, 0.05)
    if kind == "rect":
        return Top(
            kind,
            height,
            thickness,
            extent * rng.uniform(1.25, 1.7),
            extent * rng.uniform(0.65, 0.85),
        )
    return Top(kind, height, thickness, extent, extent)


def table_symmetry(top_kind: str, style: str) -> Symmetry:
    """Exact symmetry: rect tops give order 2, square or round order 4, round on a disc: all."""
    if top_kind == "rect":
        return Symmetry(_TWO_MIRRORS, 2)
    if top_kind == "round" and style == "pedestal_disc":
        return Symmetry(_TWO_MIRRORS, 0)
    return Symmetry(_TWO_MIRRORS + DIAGONAL_MIRRORS, 4)


def generate_table(seed: int) -> Shape:
    """A table in canonical pose (y up, long side along x, bbox diagonal 1), from ``seed``."""
    # Keyed by category too, so chair k and table k do not draw the same random stream.
    rng = np.random.default_rng([seed, 1])
    style = _choose(rng, _STYLE_P)
    top = sample_top(rng, _choose(rng, _TOP_P[style]))
    mesh = merge([top_mesh(top), *BASES[style](rng, top)])
    return make_shape("table", seed, style, mesh, table_symmetry(top.kind, style))
