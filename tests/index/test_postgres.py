"""The catalog in PostgreSQL (index/postgres/), against a real server (tests/conftest.py)."""

import threading
import time

import numpy as np
import psycopg
import pytest
from psycopg.types.json import Jsonb

from index.postgres import (
    CHANNEL,
    SCHEMA_VERSION,
    CategoryMismatch,
    IdempotencyConflict,
    ModelNotFound,
    UnknownCategory,
    VersionMismatch,
    connect,
)
from index.store import CadModel

EXTRACTOR = {"name": "test", "version": "1", "voxel_size": 0.03}
G = 2


@pytest.fixture
def catalog(db_url):
    with connect(db_url) as cat:
        yield cat


def _model(cad_id, category="chair", seed=0, n=20, channels=4, dim=8, g=None):
    rng = np.random.default_rng(seed)
    return CadModel(
        cad_id,
        category,
        f"src/{cad_id}.npy",
        rng.normal(size=(n, 3)).astype(np.float32),
        rng.normal(size=(n, channels)).astype(np.float32),
        rng.normal(size=dim).astype(np.float32),
        g,
    )


def _upsert(catalog, model, **kw):
    return catalog.upsert_model(model, symmetry_classes=G, extractor=EXTRACTOR, **kw)


def _count(catalog, table):
    with psycopg.connect(catalog.url) as conn:
        return conn.execute(f"SELECT count(*) FROM {table}").fetchone()[0]


def _same_arrays(a: CadModel, b: CadModel) -> bool:
    pairs = ((a.xyz, b.xyz), (a.local, b.local), (a.global_, b.global_))
    return all(x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
               for x, y in pairs)  # fmt: skip


def test_models_round_trip_bit_for_bit(catalog):
    models = [_model(f"chair-{i}", seed=i, n=10 + i, g=4 if i == 1 else None) for i in range(3)]
    models.append(_model("table-0", "table", seed=9, n=7))
    for m in models:
        _upsert(catalog, m, scale=2.5 if m.category == "chair" else 1.0)
    snapshot = catalog.load()
    assert snapshot.seq == 4 and sorted(snapshot.categories) == ["chair", "table"]
    chair = snapshot.categories["chair"]
    assert (chair.symmetry_classes, chair.extractor, chair.scale) == (G, EXTRACTOR, 2.5)
    got = {m.cad_id: m for d in snapshot.categories.values() for m in d.models}
    for m in models:
        assert _same_arrays(got[m.cad_id], m)
        assert (got[m.cad_id].source, got[m.cad_id].symmetry_classes) == (
            m.source,
            m.symmetry_classes,
        )
    assert _same_arrays(catalog.model("chair", "chair-2"), models[2])
    assert [m.cad_id for m in catalog.read_category("chair").models] == ["chair-0", "chair-1",
                                                                         "chair-2"]  # fmt: skip
    index = snapshot.to_index()  # what the service serves today, built from the database
    assert index.categories["chair"].search(models[1].global_, 1)[0][0] == "chair-1"


def test_descriptors_hold_ids_versions_and_vectors_only(catalog):
    models = [_model(f"chair-{i}", seed=i) for i in range(3)]
    versions = [_upsert(catalog, m).version for m in models]
    d = catalog.descriptors("chair")
    assert d.cad_ids == ("chair-0", "chair-1", "chair-2") and d.seq == 3
    assert d.versions.tolist() == versions
    assert d.global_.dtype == np.float32 and d.global_.shape == (3, 8)
    assert d.global_.tobytes() == np.stack([m.global_ for m in models]).tobytes()
    with pytest.raises(UnknownCategory, match="'sofa' is not in the catalog"):
        catalog.descriptors("sofa")
    with pytest.raises(ModelNotFound):
        catalog.model("chair", "chair-9")


def test_replacing_a_model_bumps_its_version(catalog):
    first = _upsert(catalog, _model("chair-0", seed=0))
    assert first.created and first.category_created
    second = _upsert(catalog, _model("chair-0", seed=1))
    assert not second.created and not second.category_created
    assert second.version > first.version and second.seq > first.seq
    assert catalog.version("chair", "chair-0") == second.version
    assert _same_arrays(catalog.model("chair", "chair-0"), _model("chair-0", seed=1))
    assert _count(catalog, "models") == 1


def test_if_match_mismatch_is_refused_and_writes_nothing(catalog):
    v1 = _upsert(catalog, _model("chair-0")).version
    with pytest.raises(VersionMismatch, match="is at version") as exc:
        _upsert(catalog, _model("chair-0", seed=1), if_match=v1 + 100)
    assert (exc.value.expected, exc.value.actual) == (v1 + 100, v1)
    with pytest.raises(VersionMismatch, match="is absent"):
        _upsert(catalog, _model("chair-1"), if_match=1)
    assert _count(catalog, "changes") == 1 and catalog.version("chair", "chair-0") == v1
    v2 = _upsert(catalog, _model("chair-0", seed=1), if_match=v1).version
    with pytest.raises(VersionMismatch):
        catalog.delete_model("chair", "chair-0", if_match=v1)
    catalog.delete_model("chair", "chair-0", if_match=v2)


def test_an_idempotent_replay_returns_the_first_result_and_writes_nothing(catalog):
    first = _upsert(catalog, _model("chair-0"), idempotency_key="k-1")
    changes, version = _count(catalog, "changes"), catalog.version("chair", "chair-0")
    assert _upsert(catalog, _model("chair-0"), idempotency_key="k-1") == first
    assert _count(catalog, "changes") == changes and catalog.version("chair", "chair-0") == version
    with pytest.raises(IdempotencyConflict, match="'k-1'"):
        _upsert(catalog, _model("chair-0", seed=5), idempotency_key="k-1")
    assert _upsert(catalog, _model("chair-0"), idempotency_key="k-2").version > version


def test_delete_removes_the_model_then_its_category(catalog):
    _upsert(catalog, _model("chair-0"))
    v = _upsert(catalog, _model("chair-1", seed=1)).version
    gone = catalog.delete_model("chair", "chair-1")
    assert gone.version == v and not gone.category_removed
    with pytest.raises(ModelNotFound, match="'chair-1' is not in category 'chair'"):
        catalog.delete_model("chair", "chair-1")
    assert catalog.delete_model("chair", "chair-0").category_removed
    assert catalog.load().categories == {}
    with pytest.raises(ModelNotFound):
        catalog.delete_model("chair", "chair-0")
    # The category is created afresh, with other features this time.
    again = _upsert(catalog, _model("chair-0", dim=16))
    assert again.created and again.category_created


def test_an_existing_category_refuses_other_features(catalog):
    _upsert(catalog, _model("chair-0"))
    with pytest.raises(CategoryMismatch, match="do not match category 'chair'"):
        _upsert(catalog, _model("chair-1", dim=16))
    with pytest.raises(CategoryMismatch, match="was built with"):
        catalog.upsert_model(_model("chair-1"), symmetry_classes=G,
                             extractor={**EXTRACTOR, "version": "2"})  # fmt: skip
    with pytest.raises(CategoryMismatch, match="scale"):
        _upsert(catalog, _model("chair-1"), scale=3.0)


@pytest.mark.parametrize("same_features", [True, False])
def test_two_creators_of_one_category_at_once(db_url, same_features):
    """Each thread has its own connections; a barrier lines them up on one new category."""
    writers = [connect(db_url) for _ in range(4)]
    try:
        for round_ in range(5):
            category = f"cat{round_}"
            barrier = threading.Barrier(len(writers))
            outcomes: list = [None] * len(writers)

            def create(i, category=category, barrier=barrier, outcomes=outcomes):
                dim = 8 if same_features or i % 2 == 0 else 16
                barrier.wait()
                try:
                    outcomes[i] = _upsert(writers[i], _model(f"m{i}", category, seed=i, dim=dim))
                except CategoryMismatch as exc:
                    outcomes[i] = exc

            threads = [threading.Thread(target=create, args=(i,)) for i in range(len(writers))]
            for t in threads:
                t.start()
            for t in threads:
                t.join(timeout=30)
            done = [o for o in outcomes if not isinstance(o, Exception)]
            refused = [o for o in outcomes if isinstance(o, CategoryMismatch)]
            assert len(done) + len(refused) == len(writers)  # nothing else was raised
            assert sum(o.category_created for o in done) == 1
            assert not refused if same_features else len(refused) == len(writers) // 2
    finally:
        for w in writers:
            w.close()


def test_a_creator_waits_for_one_in_flight_and_joins_its_category(catalog):
    """The race forced: another transaction has inserted the category and not committed."""
    other = psycopg.connect(catalog.url)
    other.execute(
        "INSERT INTO categories (name, scale, extractor, symmetry_classes, local_channels,"
        " global_dim) VALUES ('chair', 1.0, %s, 2, 4, 8)",
        (Jsonb(EXTRACTOR),),
    )
    result = []
    t = threading.Thread(target=lambda: result.append(_upsert(catalog, _model("chair-0"))))
    t.start()
    t.join(timeout=0.5)
    assert t.is_alive()  # waiting for the other creator
    other.commit()
    other.close()
    t.join(timeout=10)
    assert result and result[0].created and not result[0].category_created


def test_changes_since_lists_commits_in_order(catalog):
    seqs = [_upsert(catalog, _model(f"chair-{i}", seed=i)).seq for i in range(3)]
    seqs.append(catalog.delete_model("chair", "chair-1").seq)
    changes = catalog.changes_since(0)
    assert [c.seq for c in changes] == seqs == sorted(seqs)
    assert [(c.cad_id, c.kind) for c in changes] == [
        ("chair-0", "upsert"), ("chair-1", "upsert"), ("chair-2", "upsert"),
        ("chair-1", "delete"),
    ]  # fmt: skip
    assert changes[3].version == changes[1].version  # a delete names the version it removed
    assert [c.seq for c in catalog.changes_since(seqs[1])] == seqs[2:]
    assert catalog.changes_since(seqs[-1]) == [] and catalog.last_seq() == seqs[-1]


def test_a_listener_hears_a_commit_within_2_s(catalog):
    with catalog.listen() as listener:
        started = time.monotonic()
        written = _upsert(catalog, _model("chair-0"))
        heard = next(listener.changes(timeout=2.0), None)
        elapsed = time.monotonic() - started
    assert heard is not None, f"no notification on {CHANNEL} within 2 s"
    assert elapsed < 2.0
    assert (heard.seq, heard.category, heard.cad_id, heard.kind, heard.version) == (
        written.seq, "chair", "chair-0", "upsert", written.version,
    )  # fmt: skip


def test_an_upsert_into_2000_models_touches_one_row(catalog):
    _upsert(catalog, _model("chair-0"))
    with psycopg.connect(catalog.url) as conn:
        # The other 1,999 models are copies made in SQL: the write below is what is measured.
        conn.execute(
            "INSERT INTO models SELECT category, cad_id || '-' || i, version, symmetry_classes,"
            " source, n_points, global_, global_shape, global_dtype, xyz, xyz_shape, xyz_dtype,"
            " local, local_shape, local_dtype, created_at, updated_at"
            " FROM models, generate_series(1, 1999) AS i"
        )
        conn.commit()
        rows = "SELECT cad_id, xmin::text, ctid::text FROM models WHERE category = 'chair'"
        before = dict((r[0], r[1:]) for r in conn.execute(rows))
        category_before = conn.execute("SELECT xmin::text FROM categories").fetchone()
        conn.commit()
        changes = _count(catalog, "changes")
        _upsert(catalog, _model("chair-0-1000", seed=3))
        after = dict((r[0], r[1:]) for r in conn.execute(rows))
        category_after = conn.execute("SELECT xmin::text FROM categories").fetchone()
    assert len(before) == len(after) == 2000
    assert [k for k in after if after[k] != before[k]] == ["chair-0-1000"]
    assert category_after == category_before  # the category row is not rewritten
    assert _count(catalog, "changes") == changes + 1


def test_the_schema_is_created_once_and_versioned(db_url):
    for _ in range(2):
        with connect(db_url):
            pass
    with psycopg.connect(db_url) as conn:
        versions = [r[0] for r in conn.execute("SELECT version FROM schema_version")]
    assert versions == list(range(1, SCHEMA_VERSION + 1))
