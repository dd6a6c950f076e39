"""Copying a catalog between stores (index/migrate.py): a folder to PostgreSQL and back, against
a real server (tests/conftest.py's postgres_url)."""

import dataclasses
import json

import numpy as np
import psycopg
import pytest

from index.migrate import NotEmpty, migrate, same_catalog
from index.postgres import CatalogNotEmpty, bulk, connect
from index.store import CadIndex, upsert_models, write_category
from index.stores import load_catalog


def _assert_identical(a: CadIndex, b: CadIndex) -> None:
    """The same categories and models, every array bit for bit (versions aside)."""
    assert list(a.categories) == list(b.categories)
    for name, cat in a.categories.items():
        other = b.categories[name]
        assert (cat.symmetry_classes, cat.extractor, cat.scale) == (
            other.symmetry_classes, other.extractor, other.scale,
        )  # fmt: skip
        assert sorted(cat.cad_ids) == sorted(other.cad_ids)
        for cad_id in cat.cad_ids:
            m, n = cat.get(cad_id), other.get(cad_id)
            assert (m.source, m.symmetry_classes) == (n.source, n.symmetry_classes)
            for x, y in ((m.xyz, n.xyz), (m.local, n.local), (m.global_, n.global_)):
                assert x.dtype == y.dtype == np.float32 and x.shape == y.shape
                assert x.tobytes() == y.tobytes()
    assert same_catalog(a, b)


def _nearest(index: CadIndex) -> dict:
    """Each category's 3 nearest models to every model's descriptor, slightly moved."""
    rng = np.random.default_rng(0)
    out = {}
    for name, cat in index.categories.items():
        for cad_id in sorted(cat.cad_ids):
            g = cat.get(cad_id).global_
            query = g + rng.normal(0, 1e-3, g.shape).astype(np.float32)
            out[name, cad_id] = [(i, round(d, 5)) for i, d in cat.search(query, 3)]
    return out


def test_a_folder_migrated_to_postgres_serves_the_same_catalog(small_index, db_url):
    copied = migrate(small_index, db_url)
    assert (copied.categories, copied.models, copied.removed, copied.written) == (2, 16, 0, True)
    folder, db = load_catalog(small_index), load_catalog(db_url)
    _assert_identical(folder, db)
    assert _nearest(folder) == _nearest(db)
    # Versions are the seqs of the database's changes, in the folder's order, never reused.
    versions = [db.categories[c].get(i).version for c in ("chair", "table")
                for i in sorted(db.categories[c].cad_ids)]  # fmt: skip
    assert len(set(versions)) == 16 and db.seq == max(versions)


def test_a_copy_in_batches_reports_progress_and_feeds_each_change(small_index, db_url, monkeypatch):
    """Batches of 3 (16 models: 6 batches): the same catalog as one batch, each model a change
    of its own in the feed, progress up to the total, and a database-to-database copy."""
    monkeypatch.setattr(bulk, "BATCH", 3)
    seen = []
    migrate(small_index, db_url, progress=lambda done, total: seen.append((done, total)))
    assert seen == [(min(n, 16), 16) for n in range(3, 19, 3)]
    _assert_identical(load_catalog(small_index), load_catalog(db_url))
    with connect(db_url) as catalog:
        changes = catalog.changes_since(0)
    db = load_catalog(db_url)
    assert [c.seq for c in changes] == list(range(1, 17))
    assert {(c.category, c.cad_id, c.version) for c in changes} == {
        (m.category, m.cad_id, m.version) for cat in db.categories.values() for m in cat.data.models
    }
    other = db_url.rsplit("/", 1)[0] + "/postgres"
    with psycopg.connect(other, autocommit=True) as conn:
        conn.execute("DROP DATABASE IF EXISTS copy_of_copy WITH (FORCE)")
        conn.execute("CREATE DATABASE copy_of_copy")
    try:
        copy = db_url.rsplit("/", 1)[0] + "/copy_of_copy"
        assert migrate(db_url, copy).models == 16
        _assert_identical(load_catalog(small_index), load_catalog(copy))
    finally:
        with psycopg.connect(other, autocommit=True) as conn:
            conn.execute("DROP DATABASE copy_of_copy WITH (FORCE)")


def test_running_it_again_changes_nothing(small_index, db_url):
    migrate(small_index, db_url)
    with connect(db_url) as catalog:
        seq = catalog.last_seq()
        again = migrate(small_index, db_url)
        assert not again.written and catalog.last_seq() == seq
    _assert_identical(load_catalog(small_index), load_catalog(db_url))


def test_another_catalog_in_the_destination_is_refused_unless_replaced(
    small_index, db_url, tmp_path
):
    migrate(small_index, db_url)
    chairs = tmp_path / "chairs"
    chair = load_catalog(small_index).categories["chair"].data
    write_category(chairs, dataclasses.replace(chair, models=chair.models[:3]))
    with pytest.raises(NotEmpty, match="--replace"):
        migrate(chairs, db_url)
    assert migrate(chairs, db_url, if_empty=True).skipped
    _assert_identical(load_catalog(small_index), load_catalog(db_url))  # untouched
    copied = migrate(chairs, db_url, replace=True)
    assert (copied.models, copied.removed) == (3, 16)
    db = load_catalog(db_url)
    _assert_identical(load_catalog(chairs), db)  # the table category is gone too
    with connect(db_url) as catalog, pytest.raises(CatalogNotEmpty):
        catalog.write_categories((chair,), clear="none")


def test_the_round_trip_back_to_a_folder_keeps_the_versions(small_index, db_url, tmp_path):
    migrate(small_index, db_url)
    back = tmp_path / "back"
    migrate(db_url, back)
    db, folder = load_catalog(db_url), load_catalog(back)
    _assert_identical(load_catalog(small_index), folder)
    assert _nearest(folder) == _nearest(load_catalog(small_index))
    for name, cat in db.categories.items():
        assert {i: cat.get(i).version for i in cat.cad_ids} == {
            i: folder.categories[name].get(i).version for i in cat.cad_ids
        }
    seq = json.loads((back / "manifest.json").read_text())["seq"]
    assert seq == folder.seq >= max(m.version for c in db.categories.values()
                                    for m in c.data.models)  # fmt: skip
    # The folder's next write gets a version above every copied one.
    chair = folder.categories["chair"]
    model = chair.data.models[0]
    data, _ = upsert_models(
        back, "chair", (model,), symmetry_classes=2, extractor=chair.extractor, scale=chair.scale
    )
    assert next(m for m in data.models if m.cad_id == model.cad_id).version == seq + 1


def test_a_folder_replaced_by_a_copy_never_reuses_a_version(small_index, tmp_path):
    dest = tmp_path / "dest"
    migrate(small_index, dest)
    before = json.loads((dest / "manifest.json").read_text())["seq"]
    chair = load_catalog(small_index).categories["chair"].data
    other = tmp_path / "other"
    write_category(other, dataclasses.replace(chair, models=chair.models[:2]))
    with pytest.raises(NotEmpty):
        migrate(other, dest)
    migrate(other, dest, replace=True)
    index = load_catalog(dest)
    assert list(index.categories) == ["chair"] and len(index.categories["chair"]) == 2
    assert all(m.version > before for m in index.categories["chair"].data.models)


def test_an_empty_or_same_source_is_an_error(small_index, tmp_path):
    with pytest.raises(ValueError, match="same"):
        migrate(small_index, small_index)
    with pytest.raises(FileNotFoundError):
        migrate(tmp_path / "nowhere", tmp_path / "dest")
