"""A folder of one category's shape files as training data: `corsair train --source DIR`.

The files are read as `corsair index build --source DIR` reads them (service.catalog.model_files:
every supported suffix, sorted by name; service.pointcloud.readers: meshes sampled on their
surface), with as many points per mesh as a PC15k cloud has. Every shape is put in NCC as the
PC15k loader does (data.normalise): the folder's shapes must share one canonical pose (y up).

The split is fixed by the file names alone: the last `holdout` fraction of the sorted names
(rounded up, at least `min_holdout`) is held out, the rest trains. It is the order in which
`corsair eval` splits a folder (the first shapes are the database, the last the queries), so
`corsair eval --database D --queries H` on the same folder scores exactly the held-out shapes.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

from model.shapes import Symmetry
from model.shapes.shape import X_MIRROR
from model.train.data import ASSUMED_SYMMETRY, TrainShape, normalise, symmetry_maps
from service.catalog import model_files
from service.errors import InvalidPointCloud
from service.pointcloud.readers import read_point_cloud

log = logging.getLogger(__name__)

MIN_TRAINING = 3  # a Chamfer matrix needs a positive and a negative beside the anchor
# A category the project does not know: the left-right mirror of ShapeNet's canonical frames.
NEW_CATEGORY_SYMMETRY = Symmetry((X_MIRROR,), 1)


@dataclass(frozen=True)
class SourceSplit:
    """The folder's shapes in NCC: `train` and `held_out` are disjoint, in file-name order."""

    folder: Path
    train: list[TrainShape]
    held_out: list[TrainShape]
    skipped: tuple[str, ...]  # unreadable files, by name

    def summary(self) -> dict:
        return {
            "source": str(self.folder),
            "train": [s.shape_id for s in self.train],
            "held_out": [s.shape_id for s in self.held_out],
            "skipped": list(self.skipped),
        }


def holdout_count(n: int, fraction: float, minimum: int) -> int:
    """How many of n shapes are held out: ceil(fraction * n), at least `minimum`."""
    held = max(minimum, math.ceil(fraction * n))
    if n - held < MIN_TRAINING:
        raise ValueError(
            f"{n} shapes cannot hold out {held} and train on {MIN_TRAINING} or more: "
            f"give at least {held + MIN_TRAINING} shape files"
        )
    return held


def load_source(
    folder: str | Path,
    category: str,
    *,
    holdout: float = 0.2,
    min_holdout: int = 3,
    mesh_points: int = 15_000,
) -> SourceSplit:
    """Read, normalise and split the shape files of folder; unreadable files are skipped with
    a warning (as `corsair index build` does). Symmetries for the negatives: the category's
    assumed ones when the project knows it (data.ASSUMED_SYMMETRY), else the x mirror."""
    folder = Path(folder)
    files = model_files(folder)
    sym = symmetry_maps(ASSUMED_SYMMETRY.get(category, NEW_CATEGORY_SYMMETRY))
    shapes, skipped = [], []
    for path in files:
        try:
            xyz = read_point_cloud(path, mesh_points=mesh_points)
        except InvalidPointCloud as exc:
            log.warning("skipping %s: %s", path, exc)
            skipped.append(path.name)
            continue
        shapes.append(TrainShape(path.stem, "real", normalise(xyz), None, sym))
    held = holdout_count(len(shapes), holdout, min_holdout)
    log.info("%s: %d shapes, the last %d held out", folder, len(shapes), held)
    return SourceSplit(folder, shapes[:-held], shapes[-held:], tuple(skipped))
