"""What the eval registers against: the split of the shapes into database models and queries
(load), the database's index encoded with each category's extractor (fresh, or cached in
OUT/index), and our two pipelines on it with every model prepared. `corsair eval` (runner.py),
the leave-one-out study (loo.py) and bench/ab.py set up from here."""

import json
import logging
import tempfile
from pathlib import Path

from bench.eval.data import CategorySplit, load_folder, load_generated
from index.store import CadIndex, write_category
from service.catalog import encode_models
from service.factories import Extractors, get_engine
from service.pipeline import Pipeline
from service.settings import Settings

log = logging.getLogger("corsair.eval")


def load(
    data: Path | None, n_database: int, n_queries: int, seed: int, symmetry: str = "detected"
) -> list[CategorySplit]:
    """The split of `data` (a folder of category folders), or of generated shapes when None
    (their symmetry is exact, whatever `symmetry` says)."""
    if data is None:
        return load_generated(n_database, n_queries, seed)
    return load_folder(data, n_database, n_queries, symmetry)


def build_index(splits, extractors: Extractors, settings: Settings, index_dir: Path) -> CadIndex:
    """Encode every database shape with its category's extractor into index_dir."""
    m = settings.matching
    for split in splits:
        items = [(s.shape_id, s.source, s.xyz) for s in split.database]
        g = m.symmetry_classes.get(split.category, m.default_symmetry_classes)
        extractor = extractors.for_category(split.category)
        write_category(index_dir, encode_models(split.category, items, extractor, g))
    return CadIndex.load(index_dir)


def cached_index(splits, extractors: Extractors, settings: Settings, folder: Path) -> CadIndex:
    """Reuse folder's index when it was built from the same shapes with the same features."""
    key = {
        "features": settings.features.model_dump(mode="json"),
        "extractors": {s.category: extractors.for_category(s.category).describe() for s in splits},
        "database": {s.category: [x.shape_id for x in s.database] for s in splits},
    }
    stamp = folder / "eval-key.json"
    if stamp.is_file() and json.loads(stamp.read_text()) == key:
        log.info("reusing the cached index %s", folder)
        return CadIndex.load(folder)
    index = build_index(splits, extractors, settings, folder)
    stamp.write_text(json.dumps(key))
    return index


def fresh_or_cached_index(
    splits, extractors: Extractors, settings: Settings, out: Path, cache: bool
) -> CadIndex:
    """A fresh index (fresh_index), or with cache the one in out/index when it matches."""
    if cache:
        return cached_index(splits, extractors, settings, out / "index")
    return fresh_index(splits, extractors, settings)


def fresh_index(splits, extractors: Extractors, settings: Settings) -> CadIndex:
    """The index of the splits' databases, built in a temporary folder (read into memory, so
    the folder goes at once)."""
    with tempfile.TemporaryDirectory(prefix="corsair-eval-") as tmp:
        return build_index(splits, extractors, settings, Path(tmp))


def pipelines(
    index: CadIndex, extractors: Extractors, settings: Settings
) -> tuple[Pipeline, Pipeline]:
    """Ours with and without symmetry-aided matching, sharing one index and its extractors."""
    matching = settings.matching.model_copy(update={"use_symmetry": False})
    plain = settings.model_copy(update={"matching": matching})
    with_sym = Pipeline(index, extractors, get_engine(settings), settings)
    return with_sym, Pipeline(index, extractors, get_engine(plain), plain)


def warm_cad_splits(pipeline: Pipeline) -> None:
    """Prepare every CAD model now (its symmetry split, KD-tree, distance field and ICP grid), as a
    running service has them cached after its first requests, so that no method's timing
    includes a one-off per-model cost."""
    for cad, g in pipeline.indexed_models():
        pipeline.engine.prepare(cad, g)


def shape_symmetries(splits) -> dict:
    """(category, shape_id) -> (rotation_order, symmetry_centre) of every shape, the queries'
    too (metrics.either_symmetry takes both sides')."""
    return {
        (s.category, x.shape_id): (x.rotation_order, x.symmetry_centre)
        for s in splits
        for x in s.database + s.queries
    }
