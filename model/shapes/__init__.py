"""Procedural CAD-like chairs and tables (numpy only), standing in for ShapeNet models.

Every shape is a closed-primitive triangle mesh in a category-canonical pose like ShapeNet's:
y up, bounding box centred at the origin, bounding-box diagonal 1. Chairs face +z and mirror
about x = 0. Symmetries are recorded exactly in `Shape.symmetry`. Same seed, same shape.
"""

from __future__ import annotations

from .chairs import CHAIR_STYLES, generate_chair
from .mesh import sample_surface
from .shape import Shape, Symmetry, write_obj
from .tables import TABLE_STYLES, generate_table

CATEGORIES = ("chair", "table")
STYLES = {"chair": CHAIR_STYLES, "table": TABLE_STYLES}

_GENERATORS = {"chair": generate_chair, "table": generate_table}


def generate(category: str, seed: int) -> Shape:
    """The shape of ``category`` ("chair" or "table") for integer ``seed``."""
    if category not in CATEGORIES:
        raise ValueError(
            f"unknown shape category {category!r}; known categories: {', '.join(CATEGORIES)}"
        )
    return _GENERATORS[category](int(seed))


__all__ = [
    "CATEGORIES",
    "STYLES",
    "Shape",
    "Symmetry",
    "generate",
    "generate_chair",
    "generate_table",
    "sample_surface",
    "write_obj",
]
