"""Shapes to evaluate on, and the fixed split of each category into database and queries.

Every shape is xyz (N, 3) float32 in its category-canonical pose (y up), as the CAD database
expects. Queries are never in the database: the first `n_database` shapes of a category (sorted by
id) are the database, the last `n_queries` the held-out queries.
"""

import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench.eval.metrics import MIN_SYMMETRY_POINTS, detect_rotation_order, symmetry_centre
from service.catalog import model_files
from service.pointcloud.readers import read_point_cloud

log = logging.getLogger("corsair.eval")

# ShapeNet synset ids of the categories we serve.
SYNSETS = {"03001627": "chair", "04379243": "table"}
# Rotations about +y that map a real shape onto itself, which the data does not say: by default
# detected per shape (metrics.detect_rotation_order); with symmetry="assumed", the category's
# (the evaluation before December 2026): chairs none (a mirror plane only), tables a half turn.
ASSUMED_ROTATION_ORDER = {"chair": 1, "table": 2}
ASSUMED, DETECTED, EXACT = "assumed for the category", "detected per shape", "exact (generated)"
ASSUMED_FEW_POINTS = "assumed for the category (too few points to detect)"
SYMMETRY_MODES = ("detected", "assumed")
# ../shared/data/shapenet_pc15k beside the repository checkout.
SHAPENET_PC15K = Path(__file__).resolve().parents[3] / "shared" / "data" / "shapenet_pc15k"


@dataclass(frozen=True, eq=False)
class EvalShape:
    """One shape in canonical pose; rotation_order: its rotations about +y (1 none, 0 every),
    about the vertical axis through symmetry_centre."""

    shape_id: str
    category: str
    xyz: np.ndarray  # (N, 3) float32
    rotation_order: int
    symmetry_source: str  # EXACT, DETECTED or ASSUMED
    source: str  # the file, or the generator and seed
    symmetry_centre: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (x, 0, z)


@dataclass(frozen=True)
class CategorySplit:
    category: str
    database: tuple[EvalShape, ...]
    queries: tuple[EvalShape, ...]


def default_data() -> Path | None:
    """The ShapeNet PC15k folder when it is present, else None (generated shapes)."""
    return SHAPENET_PC15K if SHAPENET_PC15K.is_dir() else None


def split(category: str, shapes: list[EvalShape], n_database: int, n_queries: int):
    """First n_database shapes -> database, last n_queries -> queries (disjoint)."""
    if n_database < 1 or n_queries < 1:
        raise ValueError("the database and the queries need at least one shape each")
    if n_database + n_queries > len(shapes):
        raise ValueError(
            f"{category}: {len(shapes)} shapes cannot give {n_database} database models and "
            f"{n_queries} disjoint queries; lower --database or --queries"
        )
    return CategorySplit(category, tuple(shapes[:n_database]), tuple(shapes[-n_queries:]))


def load_folder(
    root: Path, n_database: int, n_queries: int, symmetry: str = "detected"
) -> list[CategorySplit]:
    """One split per sub-folder of root (a ShapeNet synset id or a category name). symmetry:
    "detected" (each shape's rotations about up, from its points) or "assumed" (the category's)."""
    if symmetry not in SYMMETRY_MODES:
        raise ValueError(f"symmetry must be one of {', '.join(SYMMETRY_MODES)}; got {symmetry!r}")
    folders = sorted(p for p in Path(root).iterdir() if p.is_dir())
    if not folders:
        raise FileNotFoundError(f"{root} has no category sub-folders of shape files")
    splits = []
    for folder in folders:
        category = SYNSETS.get(folder.name, folder.name)
        shapes = []
        for path in model_files(folder):
            xyz = read_point_cloud(path)
            if symmetry == "detected" and len(xyz) >= 2 * MIN_SYMMETRY_POINTS:
                order, source, centre = detect_rotation_order(xyz), DETECTED, symmetry_centre(xyz)
            else:  # as before detection: the category's, about the axis through the origin
                source = ASSUMED if symmetry == "assumed" else ASSUMED_FEW_POINTS
                order, centre = ASSUMED_ROTATION_ORDER.get(category, 1), np.zeros(3)
            shapes.append(EvalShape(path.stem, category, xyz, order, source, str(path), centre))
        few = sum(s.symmetry_source == ASSUMED_FEW_POINTS for s in shapes)
        if few:
            log.warning(
                "%s: %d of %d shapes have under %d points, too few to detect their symmetry; "
                "the category's is assumed for them",
                category, few, len(shapes), 2 * MIN_SYMMETRY_POINTS,
            )  # fmt: skip
        splits.append(split(category, shapes, n_database, n_queries))
    return splits


def symmetry_summary(split: CategorySplit) -> str:
    """How the split's shapes got their symmetry, for the report: one source, or the counts."""
    counts = Counter(s.symmetry_source for s in split.database + split.queries)
    if len(counts) == 1:
        return next(iter(counts))
    return ", ".join(f"{source} for {n}" for source, n in counts.most_common())


def load_generated(
    n_database: int, n_queries: int, seed: int = 0, n_points: int = 5_000
) -> list[CategorySplit]:
    """Procedural chairs and tables (model/shapes) with their exact symmetry, seeds seed, ..."""
    from model.shapes import CATEGORIES, generate

    splits = []
    for category in CATEGORIES:
        shapes = []
        for i in range(seed, seed + n_database + n_queries):
            shape = generate(category, i)
            xyz = shape.sample(n_points, seed=i)
            order = shape.symmetry.rotation_order
            source = f"generated:{category}:seed={i}:{shape.style}"
            shapes.append(EvalShape(f"gen-{category}-{i:04d}", category, xyz, order, EXACT, source))
        splits.append(split(category, shapes, n_database, n_queries))
    return splits
