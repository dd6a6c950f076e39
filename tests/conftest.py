"""Shared fixtures: a small generated CAD index, built once per test session."""

from pathlib import Path

import pytest

from index.store import write_category
from service.catalog import build_generated
from service.features.classical import ClassicalExtractor
from service.settings import Settings

SHAPENET = Path(__file__).resolve().parents[2] / "shared" / "data" / "shapenet_pc15k"
SMALL_INDEX_SIZE = 8  # models per category


@pytest.fixture(scope="session")
def small_index(tmp_path_factory) -> Path:
    """An index folder with SMALL_INDEX_SIZE generated chairs and tables (seeds 0..7)."""
    out = tmp_path_factory.mktemp("index")
    extractor = ClassicalExtractor()
    for category, g in (("chair", 2), ("table", 4)):
        data = build_generated(category, SMALL_INDEX_SIZE, extractor, g, seed=0, progress=False)
        write_category(out, data)
    return out


@pytest.fixture(scope="session")
def settings(small_index) -> Settings:
    return Settings(index_dir=small_index, limits={"min_points": 32, "max_points": 20_000})
