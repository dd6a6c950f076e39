"""Building a category of the CAD index from a folder of files (one model each), or from
models already read (`encode_models`: the demo catalog of model/demo.py, the evaluation)."""

import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from index.store import CadModel, CategoryData
from service.errors import InvalidPointCloud
from service.features.base import FeatureExtractor, category_scale
from service.pointcloud.readers import SUPPORTED_SUFFIXES, read_point_cloud

log = logging.getLogger(__name__)


def model_files(source_dir: Path) -> list[Path]:
    """Every file in source_dir with a supported suffix, sorted by name; one CAD model each,
    id = stem. A folder with no such files of its own but sub-folders that hold them (PointFlow's
    ShapeNetCore.v2.PC15k keeps each synset's shapes in train/, val/ and test/) gives the files
    of all its sub-folders, at any depth, still sorted by name."""
    source_dir = Path(source_dir)
    if not source_dir.is_dir():
        raise FileNotFoundError(f"{source_dir} is not a folder")
    files = _shape_files(source_dir.iterdir())
    if not files:
        files = _shape_files(source_dir.rglob("*"))
    stems: dict[str, Path] = {}
    for path in files:
        if path.stem in stems:
            raise ValueError(f"two files give the cad_id {path.stem!r}: {stems[path.stem]}, {path}")
        stems[path.stem] = path
    return files


def _shape_files(paths) -> list[Path]:
    """The files among paths with a supported suffix, sorted by name (then path)."""
    found = [p for p in paths if p.suffix.lower() in SUPPORTED_SUFFIXES and p.is_file()]
    return sorted(found, key=lambda p: (p.name, str(p)))


def encode_models(
    category: str,
    items: list[tuple[str, str, np.ndarray]],
    extractor: FeatureExtractor,
    symmetry_classes: int,
) -> CategoryData:
    """The category of the models `items`, (cad_id, source, xyz) each, encoded by `extractor`
    at the category's canonical scale (its median bounding-box diagonal)."""
    scale = category_scale([xyz for _, _, xyz in items])
    models = []
    for cad_id, source, xyz in items:
        f = extractor.extract(xyz / scale)
        models.append(CadModel(cad_id, category, source, f.xyz, f.local, f.global_))
    return CategoryData(category, symmetry_classes, extractor.describe(), tuple(models), scale)


def build_from_folder(
    source_dir: Path,
    category: str,
    extractor: FeatureExtractor,
    symmetry_classes: int,
    mesh_points: int = 20_000,
    progress: bool = True,
) -> CategoryData:
    """Read and encode every readable model file; unreadable ones are skipped with a warning."""
    files = model_files(source_dir)
    items = []
    for path in tqdm(files, desc=f"reading {category}", disable=not progress):
        try:
            items.append((path.stem, str(path), read_point_cloud(path, mesh_points=mesh_points)))
        except InvalidPointCloud as exc:
            log.warning("skipping %s: %s", path, exc)
    if not items:
        raise ValueError(f"no readable model files in {source_dir} (suffixes {SUPPORTED_SUFFIXES})")
    return encode_models(category, items, extractor, symmetry_classes)
