"""Building a category of the CAD index: from a folder of files, or from generated shapes."""

import logging
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from index.store import CadModel, CategoryData
from service.errors import InvalidPointCloud
from service.features.base import FeatureExtractor
from service.pointcloud import SUPPORTED_SUFFIXES, read_point_cloud

log = logging.getLogger(__name__)


def model_files(source_dir: Path) -> list[Path]:
    """Every file in source_dir with a supported suffix, sorted; one CAD model each, id = stem."""
    if not source_dir.is_dir():
        raise FileNotFoundError(f"{source_dir} is not a folder")
    files = sorted(p for p in source_dir.iterdir() if p.suffix.lower() in SUPPORTED_SUFFIXES)
    stems: dict[str, Path] = {}
    for path in files:
        if path.stem in stems:
            raise ValueError(f"two files give the cad_id {path.stem!r}: {stems[path.stem]}, {path}")
        stems[path.stem] = path
    return files


def _encode(
    category: str, items: Iterable[tuple[str, str, np.ndarray]], extractor: FeatureExtractor
) -> Iterator[CadModel]:
    for cad_id, source, xyz in items:
        f = extractor.extract(xyz)
        yield CadModel(cad_id, category, source, f.xyz, f.local, f.global_)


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

    def readable() -> Iterator[tuple[str, str, np.ndarray]]:
        for path in tqdm(files, desc=f"indexing {category}", disable=not progress):
            try:
                yield path.stem, str(path), read_point_cloud(path, mesh_points=mesh_points)
            except InvalidPointCloud as exc:
                log.warning("skipping %s: %s", path, exc)

    models = tuple(_encode(category, readable(), extractor))
    if not models:
        raise ValueError(f"no readable model files in {source_dir} (suffixes {SUPPORTED_SUFFIXES})")
    return CategoryData(category, symmetry_classes, extractor.describe(), models)


def build_generated(
    category: str,
    count: int,
    extractor: FeatureExtractor,
    symmetry_classes: int,
    seed: int = 0,
    n_points: int = 5_000,
    progress: bool = True,
) -> CategoryData:
    """A demo catalog of `count` procedural shapes (model/shapes), ids demo-<category>-0000..."""
    from model.shapes import generate

    def shapes() -> Iterator[tuple[str, str, np.ndarray]]:
        for i in tqdm(range(count), desc=f"generating {category}", disable=not progress):
            shape = generate(category, seed + i)
            source = f"generated:{category}:seed={seed + i}:{shape.style}"
            yield f"demo-{category}-{i:04d}", source, shape.sample(n_points, seed=seed + i)

    models = tuple(_encode(category, shapes(), extractor))
    return CategoryData(category, symmetry_classes, extractor.describe(), models)
