"""Models' arrays read on demand from their store, through one LRU bounded in bytes
(index/model_cache.py): the budget holds, an evicted model reads back the same bytes, and a
replaced model is never served from the old entry."""

import numpy as np
import pytest

from index import model_cache
from index.model_cache import ARRAYS, ByteLRU, StaleModel
from index.postgres import connect
from index.store import CadIndex, CadModel, read_category, upsert_models, write_category
from index.stores import PostgresStore

EXTRACTOR = {"name": "test", "version": "1", "voxel_size": 0.03}


def _model(cad_id: str, seed: int, n: int = 30, category: str = "chair") -> CadModel:
    rng = np.random.default_rng(seed)
    return CadModel(
        cad_id, category, "src", rng.normal(size=(n, 3)).astype(np.float32),
        rng.normal(size=(n, 5)).astype(np.float32), rng.normal(size=8).astype(np.float32),
    )  # fmt: skip


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.fixture
def arrays_budget():
    """The process-wide cache, emptied, with its budget restored after the test."""
    budget = ARRAYS.budget
    ARRAYS.clear()
    yield ARRAYS
    ARRAYS.clear()
    ARRAYS.resize(budget)


@pytest.fixture
def folder(tmp_path):
    models = tuple(_model(f"m{i}", i, n=20 + 3 * i) for i in range(6))
    write_category(tmp_path, model_cache_data(models))
    return tmp_path


def model_cache_data(models):
    from index.store import CategoryData

    return CategoryData("chair", 2, EXTRACTOR, models)


def test_the_lru_never_exceeds_its_budget():
    rng = np.random.default_rng(0)
    lru = ByteLRU(1000)
    for step in range(500):
        key = int(rng.integers(40))
        if lru.get(key) is None:
            lru.put(key, object(), int(rng.integers(0, 400)))
        if step % 7 == 0:
            lru.charge(int(rng.integers(40)), int(rng.integers(0, 600)))
        if step == 250:
            lru.resize(300)
        assert lru.nbytes <= lru.budget
    assert lru.evictions > 0
    assert lru.put("big", "value", 301) == "value" and "big" not in lru  # over budget: not kept


def test_an_index_holds_no_arrays_and_reads_the_stored_bytes(folder, arrays_budget):
    stored = read_category(folder, "chair")  # read whole, as a write does
    index = CadIndex.load(folder)
    cat = index.categories["chair"]
    assert len(arrays_budget) == 0  # loading read descriptors only
    for m in stored.models:
        lazy = cat.get(m.cad_id)
        assert lazy.n_points == len(m.xyz) and lazy.local_dim == m.local.shape[1]
        xyz, local = lazy.arrays()
        assert _same(xyz, m.xyz) and _same(local, m.local)
        assert _same(lazy.global_, m.global_)
    assert len(arrays_budget) == len(stored.models)


def test_eviction_then_refetch_gives_the_same_arrays_within_the_budget(folder, arrays_budget):
    cat = CadIndex.load(folder).categories["chair"]
    first = {i: cat.get(i).arrays() for i in cat.cad_ids}
    one = max(x.nbytes + f.nbytes for x, f in first.values())
    arrays_budget.clear()
    arrays_budget.resize(2 * one)  # room for two models
    for _ in range(3):
        for cad_id in cat.cad_ids:
            xyz, local = cat.get(cad_id).arrays()
            assert _same(xyz, first[cad_id][0]) and _same(local, first[cad_id][1])
            assert arrays_budget.nbytes <= arrays_budget.budget
            assert len(arrays_budget) < len(cat)
    assert arrays_budget.evictions > 0
    # A reader keeps what it took: the arrays outlive their entry.
    held = cat.get("m0").arrays()
    arrays_budget.clear()
    assert _same(held[0], first["m0"][0])


def test_a_hit_returns_the_same_objects(folder, arrays_budget):
    cat = CadIndex.load(folder).categories["chair"]
    a, b = cat.get("m1").arrays(), cat.get("m1").arrays()
    assert a[0] is b[0] and a[1] is b[1]  # the per-model caches of the engine key on them


def test_a_replaced_model_is_read_at_its_new_version(folder, arrays_budget):
    old_index = CadIndex.load(folder)
    old = old_index.categories["chair"].get("m2").arrays()
    new_model = _model("m2", 99, n=41)
    data, replaced = upsert_models(
        folder, "chair", (new_model,), symmetry_classes=2, extractor=EXTRACTOR
    )
    assert replaced == ("m2",)
    for index_data in (data, CadIndex.load(folder).categories["chair"].data):
        m = next(m for m in index_data.models if m.cad_id == "m2")
        assert m.version > 1 and m.stored is not None  # read back lazily
        assert _same(m.xyz, new_model.xyz) and _same(m.local, new_model.local)
    # The older snapshot still reads the model it holds, even with its folder deleted.
    arrays_budget.clear()
    again = old_index.categories["chair"].get("m2").arrays()
    assert _same(again[0], old[0]) and _same(again[1], old[1])


def test_postgres_reads_arrays_on_demand_and_never_a_stale_version(db_url, arrays_budget):
    models = [_model(f"m{i}", i, n=20 + i) for i in range(4)]
    with connect(db_url) as catalog:
        for m in models:
            catalog.upsert_model(m, symmetry_classes=2, extractor=EXTRACTOR)
    store = PostgresStore(db_url, ttl_s=1.0, max_keys=1)
    try:
        index = store.load()
        cat = index.categories["chair"]
        assert len(arrays_budget) == 0
        for m in models:
            xyz, local = cat.get(m.cad_id).arrays()
            assert _same(xyz, m.xyz) and _same(local, m.local)
        arrays_budget.clear()  # evicted: read again, the same bytes
        assert _same(cat.get("m1").xyz, models[1].xyz)
        # Replaced by a write: the write's model is served at its new version...
        new = _model("m1", 50, n=33)
        out = store.upsert(new, symmetry_classes=2, extractor=EXTRACTOR, scale=1.0, if_match=None)
        assert out.model.stored is not None and out.model.version > cat.get("m1").version
        arrays_budget.clear()
        assert _same(out.model.xyz, new.xyz) and _same(out.model.local, new.local)
        fetched, _ = store.model_and_category("chair", "m1")
        assert _same(fetched.xyz, new.xyz)
        assert _same(store.load().categories["chair"].get("m1").local, new.local)
        # ... and the old snapshot, its entry gone, never gets the new arrays under the old
        # version.
        arrays_budget.clear()
        with pytest.raises(StaleModel):
            cat.get("m1").arrays()
    finally:
        store.close()


def test_the_shortlist_is_read_from_postgres_in_one_query(db_url, arrays_budget, monkeypatch):
    models = [_model(f"m{i}", i, n=20 + i) for i in range(5)]
    with connect(db_url) as catalog:
        for m in models:
            catalog.upsert_model(m, symmetry_classes=2, extractor=EXTRACTOR)
    store = PostgresStore(db_url, ttl_s=1.0, max_keys=1)
    try:
        cat = store.load().categories["chair"]
        shortlisted = [cat.get(m.cad_id) for m in models]
        source = shortlisted[0].stored.source
        calls = []
        arrays_of = source.catalog.arrays_of
        monkeypatch.setattr(
            source.catalog,
            "arrays_of",
            lambda refs, c: calls.append(len(refs)) or arrays_of(refs, c),
        )
        model_cache.prefetch(shortlisted[:1] + shortlisted)  # a repeat is fetched once
        assert calls == [5]
        for got, m in zip(shortlisted, models, strict=True):  # now read from the cache
            assert _same(got.xyz, m.xyz) and _same(got.local, m.local)
        assert calls == [5]
        model_cache.prefetch(shortlisted)  # all cached: no query
        assert calls == [5]
    finally:
        store.close()


def test_default_budget_is_documented():
    assert model_cache.DEFAULT_CACHE_MB == 1024
