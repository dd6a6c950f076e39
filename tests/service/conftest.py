"""The catalog stores the service tests run on: a private copy of the small index folder, or a
fresh PostgreSQL database holding the same models (the `postgres_url` server of tests/conftest.py).

`catalog` is parametrised over both: a test that takes it runs once per store, with the
location to give Settings: `index_dir` for a folder, `catalog.url` for a database."""

import shutil

import pytest

from index.postgres import connect
from index.store import CadIndex

STORES = ("folder", "postgres")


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
    url = request.getfixturevalue("db_url")
    fill(url, small_index)
    yield url


@pytest.fixture
def postgres_catalog(db_url, small_index):
    """The small index's models in a fresh PostgreSQL database (`catalog`'s postgres case)."""
    fill(db_url, small_index)
    return db_url
