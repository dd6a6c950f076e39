"""Shared fixtures: a small generated CAD index, built once per test session."""

import os
import uuid
from collections.abc import Iterator
from pathlib import Path

import psycopg
import pytest

from bench import pgserver
from index.store import write_category
from model.demo import build_generated
from service.features.classical import ClassicalExtractor
from service.settings import Settings

SHAPENET = Path(__file__).resolve().parents[2] / "shared" / "data" / "shapenet_pc15k"
SMALL_INDEX_SIZE = 8  # models per category
PER_CATEGORY_SIZE = 4  # models per category of the per-category-features index

# The test catalogs hold classical features; the shipped per-category models (model/artifacts/)
# would serve chair and table and refuse them. Set before any Settings() is made, and inherited
# by the servers the tests start; a test that wants learned models names them.
os.environ["CORSAIR_FEATURES__MODELS"] = "{}"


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


@pytest.fixture(scope="session")
def chair_model(tmp_path_factory) -> Path:
    """An untrained small encoder exported as chair.onnx (export needs torch; serving does not)."""
    pytest.importorskip("torch")
    from model.encoder.export import export_random_init

    out = tmp_path_factory.mktemp("artifacts") / "chair.onnx"
    export_random_init(out, "resunet-small", 0.03, out_channels=16, seed=1)
    return out


@pytest.fixture(scope="session")
def per_category_settings(chair_model, tmp_path_factory) -> Settings:
    """Chairs served by chair_model, tables by the default classical features, and an index of
    PER_CATEGORY_SIZE generated models per category encoded that way."""
    from service.factories import get_extractors

    out = tmp_path_factory.mktemp("per-category-index")
    settings = Settings(
        index_dir=out,
        features={"models": {"chair": chair_model}},
        limits={"min_points": 32, "max_points": 20_000},
    )
    extractors = get_extractors(settings)
    for category, g in (("chair", 2), ("table", 4)):
        extractor = extractors.for_category(category)
        data = build_generated(category, PER_CATEGORY_SIZE, extractor, g, seed=0, progress=False)
        write_category(out, data)
    return settings


# A throwaway PostgreSQL server for the tests of the catalog in PostgreSQL (index/postgres/):
@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    """postgresql://... of an empty database `corsair` on a throwaway server started for the
    test run (bench/pgserver.py). Skips when the binaries are missing, except under CI=true,
    where that fails."""
    why = pgserver.missing()
    if why:
        if os.environ.get("CI") == "true":
            pytest.fail(why)
        pytest.skip(why)
    try:
        server = pgserver.LocalPostgres.start()
    except RuntimeError as exc:
        pytest.fail(f"PostgreSQL did not start: {exc}")
    with server:
        yield server.create_database("corsair")


@pytest.fixture
def db_url(postgres_url) -> Iterator[str]:
    """postgresql://... of a fresh, empty database on the test run's server, dropped after the
    test."""
    name = f"t_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(postgres_url, autocommit=True) as conn:
        conn.execute(f"CREATE DATABASE {name}")
    yield postgres_url.rsplit("/", 1)[0] + f"/{name}"
    with psycopg.connect(postgres_url, autocommit=True) as conn:
        conn.execute(f"DROP DATABASE {name} WITH (FORCE)")
