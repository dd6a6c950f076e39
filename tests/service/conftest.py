"""The catalog stores the service tests run on: a private copy of the small index folder, or a
fresh PostgreSQL database holding the same models (the `postgres_url` server of tests/conftest.py).

`catalog` is parametrised over both: a test that takes it runs once per store, with the
location to give Settings: `index_dir` for a folder, `catalog.url` for a database."""

import shutil
import uuid

import psycopg
import pytest

from index.postgres import connect
from index.store import CadIndex

STORES = ("folder", "postgres")


def fresh_database(postgres_url: str) -> str:
    """The URL of a new, empty database on the server of `postgres_url`."""
    name = f"t_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(postgres_url, autocommit=True) as conn:
        conn.execute(f"CREATE DATABASE {name}")
    return postgres_url.rsplit("/", 1)[0] + f"/{name}"


def drop_database(postgres_url: str, url: str) -> None:
    with psycopg.connect(postgres_url, autocommit=True) as conn:
        conn.execute(f"DROP DATABASE {url.rsplit('/', 1)[1]} WITH (FORCE)")


def fill(url: str, index_dir) -> None:
    """Every model of the index folder into the catalog at url, one write each, in the folder's
    order (category, then the order of its meta.json): the first model gets version 1."""
    index = CadIndex.load(index_dir)
    with connect(url) as catalog:
        for cat in index.categories.values():
            for cad_id in cat.cad_ids:
                catalog.upsert_model(
                    cat.get(cad_id), symmetry_classes=cat.symmetry_classes,
                    extractor=cat.extractor, scale=cat.scale,
                )  # fmt: skip


@pytest.fixture(params=STORES)
def catalog(request, small_index, tmp_path):
    """The small index's 8 chairs and 8 tables in a private store: a folder or a database."""
    if request.param == "folder":
        yield str(shutil.copytree(small_index, tmp_path / "catalog"))
        return
    server = request.getfixturevalue("postgres_url")
    url = fresh_database(server)
    fill(url, small_index)
    yield url
    drop_database(server, url)


@pytest.fixture
def postgres_catalog(postgres_url, small_index):
    """The small index's models in a fresh PostgreSQL database (`catalog`'s postgres case)."""
    url = fresh_database(postgres_url)
    fill(url, small_index)
    yield url
    drop_database(postgres_url, url)
