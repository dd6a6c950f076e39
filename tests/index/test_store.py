import json

import numpy as np
import pytest

from index.store import (
    CadIndex,
    CadModel,
    CategoryData,
    delete_model,
    read_category,
    read_manifest,
    upsert_models,
    write_category,
)

EXTRACTOR = {"name": "test", "version": "1", "voxel_size": 0.03}


def _category(name, n, dim=8, seed=0):
    rng = np.random.default_rng(seed)
    models = tuple(
        CadModel(
            f"{name}-{i}",
            name,
            f"src/{i}.npy",
            rng.normal(size=(20 + i, 3)).astype(np.float32),
            rng.normal(size=(20 + i, 4)).astype(np.float32),
            rng.normal(size=dim).astype(np.float32),
        )
        for i in range(n)
    )
    return CategoryData(name, 2, EXTRACTOR, models)


def test_round_trip_keeps_every_array_and_record(tmp_path):
    data = _category("chair", 5)
    write_category(tmp_path, data)
    cat = CadIndex.load(tmp_path).categories["chair"]
    assert cat.cad_ids == [m.cad_id for m in data.models]
    assert cat.symmetry_classes == 2 and cat.extractor == EXTRACTOR
    for m in data.models:
        got = cat.get(m.cad_id)
        np.testing.assert_array_equal(got.xyz, m.xyz)
        np.testing.assert_array_equal(got.local, m.local)
        np.testing.assert_array_equal(got.global_, m.global_)
        assert got.source == m.source


def test_search_returns_the_nearest_descriptors_first(tmp_path):
    data = _category("table", 6)
    write_category(tmp_path, data)
    cat = CadIndex.load(tmp_path).categories["table"]
    query = data.models[3].global_ + 1e-3
    hits = cat.search(query, 3)
    assert hits[0][0] == "table-3"
    assert hits[0][1] == pytest.approx(1e-3 * np.sqrt(8), rel=1e-2)
    assert [d for _, d in hits] == sorted(d for _, d in hits)
    assert len(cat.search(query, 100)) == 6  # k is capped at the catalog size


def test_replacing_a_category_keeps_the_others_and_removes_the_old_files(tmp_path):
    write_category(tmp_path, _category("chair", 3))
    write_category(tmp_path, _category("table", 2))
    old_dir = read_manifest(tmp_path)["categories"]["chair"]["dir"]
    write_category(tmp_path, _category("chair", 4, seed=1))
    manifest = read_manifest(tmp_path)
    assert manifest["categories"]["chair"]["count"] == 4
    assert manifest["categories"]["table"]["count"] == 2
    assert not (tmp_path / old_dir).exists()
    assert sorted(CadIndex.load(tmp_path).categories) == ["chair", "table"]
    # Only the manifest, the lock and one folder per category remain: no temporary files.
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == [".lock", "manifest.json"]


def test_a_crash_before_the_manifest_swap_leaves_the_old_index(tmp_path, monkeypatch):
    write_category(tmp_path, _category("chair", 3))

    def crash(*_):
        raise OSError("disk full")

    monkeypatch.setattr("index.store._write_json_atomic", crash)
    with pytest.raises(OSError):
        write_category(tmp_path, _category("chair", 9))
    assert len(CadIndex.load(tmp_path).categories["chair"]) == 3


def test_loading_something_that_is_not_an_index_says_so(tmp_path):
    with pytest.raises(FileNotFoundError, match="is not a corsair index"):
        CadIndex.load(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": 99, "categories": {}}))
    with pytest.raises(ValueError, match="index format 99"):
        CadIndex.load(tmp_path)


def test_an_empty_category_is_refused(tmp_path):
    with pytest.raises(ValueError, match="no models"):
        write_category(tmp_path, CategoryData("chair", 2, EXTRACTOR, ()))


def test_the_next_write_cleans_up_after_a_crash(tmp_path, monkeypatch):
    write_category(tmp_path, _category("chair", 3))
    with monkeypatch.context() as m:
        m.setattr("index.store._write_json_atomic", lambda *_: (_ for _ in ()).throw(OSError()))
        with pytest.raises(OSError):
            write_category(tmp_path, _category("chair", 9))
    write_category(tmp_path, _category("table", 2))
    dirs = sorted(p.name.split(".")[0] for p in tmp_path.iterdir() if p.is_dir())
    assert dirs == ["chair", "table"]


# --- CAD library writes: upsert_models, delete_model, read_category, per-model G ---------------


def _model(cad_id, category="chair", seed=0, dim=8, g=None):
    rng = np.random.default_rng(seed)
    xyz, local = rng.normal(size=(30, 3)), rng.normal(size=(30, 4))
    glob = rng.normal(size=dim)
    return CadModel(cad_id, category, "upload", xyz, local, glob, g)


def _upsert(index_dir, *models, extractor=EXTRACTOR):
    category = models[0].category
    return upsert_models(index_dir, category, models, symmetry_classes=4, extractor=extractor)


def test_upsert_creates_then_replaces_in_place_and_appends(tmp_path):
    data, replaced = _upsert(tmp_path, _model("a"), _model("b"))
    assert replaced == () and data.symmetry_classes == 4
    new_a = _model("a", seed=7)
    data, replaced = _upsert(tmp_path, _model("c"), new_a)
    assert replaced == ("a",)
    cat = CadIndex.load(tmp_path).categories["chair"]
    assert cat.cad_ids == ["a", "b", "c"]  # a replaced where it was, c appended
    np.testing.assert_array_equal(cat.get("a").global_, new_a.global_.astype(np.float32))
    assert read_category(tmp_path, "chair").models[0].cad_id == "a"


def test_upsert_keeps_the_category_g_and_refuses_other_features(tmp_path):
    write_category(tmp_path, _category("chair", 2))
    data, _ = _upsert(tmp_path, _model("x"))
    assert data.symmetry_classes == 2  # the existing category's G, not the 4 passed for new ones
    other = {**EXTRACTOR, "voxel_size": 0.05}
    with pytest.raises(
        ValueError, match="was built with name='test', version='1', voxel_size=0.03"
    ):
        _upsert(tmp_path, _model("y"), extractor=other)
    with pytest.raises(ValueError, match="features of sizes"):
        _upsert(tmp_path, _model("z", dim=9))
    with pytest.raises(ValueError, match="must have category 'chair'"):
        upsert_models(tmp_path, "chair", (_model("t", "table"),), symmetry_classes=2, extractor={})
    assert len(CadIndex.load(tmp_path).categories["chair"]) == 3


def test_per_model_symmetry_round_trips_and_old_indexes_load_as_none(tmp_path):
    _upsert(tmp_path, _model("a", g=1), _model("b"))
    cat = CadIndex.load(tmp_path).categories["chair"]
    assert cat.get("a").symmetry_classes == 1 and cat.get("b").symmetry_classes is None
    meta_path = tmp_path / read_manifest(tmp_path)["categories"]["chair"]["dir"] / "meta.json"
    meta = json.loads(meta_path.read_text())
    for record in meta["models"]:
        del record["symmetry_classes"]  # as written before per-model G existed
    meta_path.write_text(json.dumps(meta))
    assert CadIndex.load(tmp_path).categories["chair"].get("a").symmetry_classes is None


def test_delete_model_and_then_the_last_one_removes_the_category(tmp_path):
    write_category(tmp_path, _category("table", 2))
    _upsert(tmp_path, _model("a"), _model("b"))
    assert [m.cad_id for m in delete_model(tmp_path, "chair", "a").models] == ["b"]
    folder = tmp_path / read_manifest(tmp_path)["categories"]["chair"]["dir"]
    assert delete_model(tmp_path, "chair", "b") is None
    assert sorted(CadIndex.load(tmp_path).categories) == ["table"]
    assert not folder.exists()
    with pytest.raises(KeyError, match="category 'chair' is not in the index"):
        delete_model(tmp_path, "chair", "b")
    with pytest.raises(KeyError, match="cad_id 'nope' is not in category 'table'"):
        delete_model(tmp_path, "table", "nope")
    with pytest.raises(KeyError, match="category 'chair' is not in the index"):
        read_category(tmp_path, "chair")


def test_a_crash_in_upsert_or_delete_leaves_the_previous_index(tmp_path, monkeypatch):
    _upsert(tmp_path, _model("a"), _model("b"))
    with monkeypatch.context() as m:
        m.setattr("index.store._write_json_atomic", lambda *_: (_ for _ in ()).throw(OSError()))
        with pytest.raises(OSError):
            _upsert(tmp_path, _model("c"))
        with pytest.raises(OSError):
            delete_model(tmp_path, "chair", "a")
    assert CadIndex.load(tmp_path).categories["chair"].cad_ids == ["a", "b"]
