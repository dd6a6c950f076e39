"""The search kinds of a category (index/search_index.py, store.CategoryIndex.search): each gives
flat's answer on a small catalog with generous parameters, snapshots keep hiding later and
removed rows whatever the kind, and the setting validates and picks by size."""

import numpy as np
import pytest
from pydantic import ValidationError

from index import search_index
from index.search_index import SearchConfig
from index.store import CadModel, CategoryData, CategoryIndex
from service.factories import get_search_config
from service.settings import CatalogSettings, Settings

GENEROUS = {
    "hnsw": SearchConfig(kind="hnsw", hnsw_ef_search=512, hnsw_ef_construction=200),
    "ivf": SearchConfig(kind="ivf", ivf_nlist=8, ivf_nprobe=8),  # every list probed
}
N = 300


def _model(cad_id, seed, dim=16):
    rng = np.random.default_rng(seed)
    return CadModel(
        cad_id, "chair", "src", rng.normal(size=(5, 3)).astype(np.float32),
        rng.normal(size=(5, 4)).astype(np.float32), rng.normal(size=dim).astype(np.float32),
    )  # fmt: skip


@pytest.fixture
def configured():
    """Set the process-wide search config for one test, and put the default back after."""
    before = search_index.current()
    yield search_index.configure
    search_index.configure(before)


def _catalog(n=N):
    models = tuple(_model(f"m{i}", i) for i in range(n))
    return CategoryData("chair", 2, {"name": "test"}, models)


def _flat(cat: CategoryIndex, q, k, configured):
    configured(SearchConfig(kind="flat"))
    return CategoryIndex(cat.data).search(q, k)


def _close(got, want):
    assert [i for i, _ in got] == [i for i, _ in want]
    assert np.allclose([d for _, d in got], [d for _, d in want], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kind", ["hnsw", "ivf"])
def test_each_kind_gives_the_flat_answer_on_a_small_catalog(kind, configured):
    configured(GENEROUS[kind])
    cat = CategoryIndex(_catalog())
    assert cat._rows.kind == kind
    queries = np.random.default_rng(7).normal(size=(20, 16)).astype(np.float32)
    got = [cat.search(q, 20) for q in queries]
    for q, hits in zip(queries, got, strict=True):
        _close(hits, _flat(cat, q, 20, configured))


@pytest.mark.parametrize("kind", ["hnsw", "ivf"])
def test_snapshots_hide_later_and_removed_rows(kind, configured):
    configured(GENEROUS[kind])
    base = CategoryIndex(_catalog(40))
    q = base.get("m3").global_
    before = base.search(q, 40)
    added = base.with_model(_model("new", 3))  # m3's descriptor under another id
    removed = added.without("m3").without("m5")
    replaced = removed.with_model(_model("m7", 99))
    assert base._rows is replaced._rows and replaced._rows.kind == kind  # shared, appended
    assert base.search(q, 40) == before and "new" not in {i for i, _ in before}
    assert sorted(added.search(q, 2)) == [("m3", 0.0), ("new", 0.0)]  # a tie, either order
    hits = removed.search(q, 41)
    assert len(hits) == 39 and not {"m3", "m5"} & {i for i, _ in hits}
    for cat in (added, removed, replaced):
        _close(cat.search(q, 50), _flat(cat, q, 50, configured))


def test_a_selector_that_hides_the_probed_lists_still_gets_every_hit(configured):
    configured(SearchConfig(kind="ivf", ivf_nlist=16, ivf_nprobe=1))
    cat = CategoryIndex(_catalog(200))
    for cad_id in cat.cad_ids[:190]:
        cat = cat.without(cad_id)
    hits = cat.search(np.zeros(16, np.float32), 10)
    assert sorted(i for i, _ in hits) == sorted(cat.cad_ids)


def test_auto_picks_flat_up_to_flat_max_and_ivf_above(configured):
    config = SearchConfig(kind="auto", flat_max=50)
    assert [config.kind_for(n) for n in (1, 50, 51)] == ["flat", "flat", "ivf"]
    configured(config)
    small = CategoryIndex(_catalog(50))
    assert small._rows.kind == "flat"
    grown = small.with_model(_model("one-more", 1000))
    assert grown._rows.kind == "ivf" and len(grown) == 51  # rebuilt past the threshold
    shrunk = grown
    for cad_id in grown.cad_ids[:26]:
        shrunk = shrunk.without(cad_id)
        assert shrunk._rows.kind == "ivf" or len(shrunk) <= 25  # flat again at half
    assert shrunk._rows.kind == "flat" and len(shrunk) == 25


def test_an_ivf_index_is_retrained_once_it_has_grown(configured):
    configured(SearchConfig(kind="ivf"))
    cat = CategoryIndex(_catalog(64))
    rows = cat._rows
    for i in range(4 * 64 - 64):
        cat = cat.with_model(_model(f"x{i}", 5000 + i))
    assert cat._rows is rows
    cat = cat.with_model(_model("last", 9999))
    assert cat._rows is not rows and cat._rows.built == len(cat) == 4 * 64 + 1


def test_flat_is_the_stored_form_whatever_the_search(tmp_path, configured):
    from index.store import CadIndex, write_category

    configured(GENEROUS["hnsw"])
    write_category(tmp_path, _catalog(30))
    loaded = CadIndex.load(tmp_path).categories["chair"]
    assert loaded._rows.kind == "hnsw"
    assert type(search_index.current()) is SearchConfig
    import faiss

    stored = next(tmp_path.glob("chair.*/global.faiss"))
    assert search_index.kind_of(faiss.read_index(str(stored))) == "flat"


def test_the_setting_validates_and_reaches_the_index():
    assert Settings().catalog.search == "auto"
    with pytest.raises(ValidationError):
        CatalogSettings(search="annoy")
    with pytest.raises(ValidationError):
        CatalogSettings(hnsw_m=1)
    with pytest.raises(ValidationError):
        CatalogSettings(flat_max=0)
    s = Settings(catalog=CatalogSettings(search="ivf", ivf_nprobe=7, flat_max=9))
    assert get_search_config(s) == SearchConfig(kind="ivf", flat_max=9, ivf_nprobe=7)


def test_the_setting_is_read_from_the_environment(monkeypatch):
    monkeypatch.setenv("CORSAIR_CATALOG__SEARCH", "hnsw")
    monkeypatch.setenv("CORSAIR_CATALOG__HNSW_EF_SEARCH", "200")
    c = Settings().catalog
    assert (c.search, c.hnsw_ef_search) == ("hnsw", 200)
