"""The folder store's versions, If-Match preconditions and durability (directory fsyncs)."""

import json
import os
import stat

import numpy as np
import pytest

from index import durable, store
from index.store import (
    CadIndex,
    CadModel,
    CategoryData,
    VersionMismatch,
    delete_model,
    read_manifest,
    upsert_models,
    write_category,
)

EXTRACTOR = {"name": "test", "version": "1", "voxel_size": 0.03}


def _model(cad_id, seed=0, category="chair"):
    rng = np.random.default_rng(seed)
    xyz, local = rng.normal(size=(20, 3)), rng.normal(size=(20, 4))
    return CadModel(cad_id, category, "src", xyz.astype(np.float32), local.astype(np.float32),
                    rng.normal(size=8).astype(np.float32))  # fmt: skip


def _upsert(folder, *models, **kw):
    return upsert_models(folder, "chair", models, symmetry_classes=2, extractor=EXTRACTOR, **kw)


def _versions(folder):
    cat = CadIndex.load(folder).categories["chair"]
    return {i: cat.get(i).version for i in cat.cad_ids}


def test_each_write_stores_its_seq_as_the_version_of_what_it_wrote(tmp_path):
    write_category(tmp_path, CategoryData("chair", 2, EXTRACTOR, (_model("a"), _model("b", 1))))
    assert _versions(tmp_path) == {"a": 1, "b": 1}
    data, _ = _upsert(tmp_path, _model("a", 2))
    assert _versions(tmp_path) == {"a": 2, "b": 1}
    assert {m.cad_id: m.version for m in data.models} == {"a": 2, "b": 1}
    delete_model(tmp_path, "chair", "a")
    assert read_manifest(tmp_path)["seq"] == 3
    _upsert(tmp_path, _model("a", 3))  # re-created: a version never used before
    assert _versions(tmp_path) == {"a": 4, "b": 1}


def test_if_match_is_checked_against_the_version_on_disk(tmp_path):
    _upsert(tmp_path, _model("a"))
    with pytest.raises(VersionMismatch) as caught:
        _upsert(tmp_path, _model("a", 1), if_match=frozenset({7}))
    assert caught.value.current == 1
    with pytest.raises(VersionMismatch) as caught:
        _upsert(tmp_path, _model("new"), if_match="*")
    assert caught.value.current is None
    _upsert(tmp_path, _model("a", 1), if_match=frozenset({1, 9}))
    _upsert(tmp_path, _model("a", 2), if_match="*")
    with pytest.raises(VersionMismatch):
        delete_model(tmp_path, "chair", "a", if_match=frozenset({1}))
    assert _versions(tmp_path) == {"a": 3}
    delete_model(tmp_path, "chair", "a", if_match=frozenset({3}))
    assert "chair" not in CadIndex.load(tmp_path).categories


def test_records_and_manifests_from_before_versions_read_as_version_1(tmp_path):
    write_category(tmp_path, CategoryData("chair", 2, EXTRACTOR, (_model("a"), _model("b", 1))))
    manifest = read_manifest(tmp_path)
    del manifest["seq"]
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    meta_path = tmp_path / manifest["categories"]["chair"]["dir"] / "meta.json"
    meta = json.loads(meta_path.read_text())
    for record in meta["models"]:
        del record["version"]
    meta_path.write_text(json.dumps(meta))
    assert _versions(tmp_path) == {"a": 1, "b": 1}
    _upsert(tmp_path, _model("a", 2))
    assert _versions(tmp_path) == {"a": 2, "b": 1}


def test_the_folder_is_fsynced_after_the_manifest_is_renamed(tmp_path, monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        kind = "dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file"
        events.append(("fsync", kind, os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", "", str(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(durable.os, "fsync", fsync)
    monkeypatch.setattr(durable.os, "replace", replace)
    _upsert(tmp_path, _model("a"))
    manifest = str(tmp_path / store.MANIFEST)
    at = events.index(("replace", "", manifest))
    assert ("fsync", "dir", str(tmp_path)) in events[at + 1 :]
    # The category folder's entries and its own entry are durable before the manifest names it.
    folder = str(tmp_path / read_manifest(tmp_path)["categories"]["chair"]["dir"])
    assert ("fsync", "dir", folder) in events[:at]
    assert ("fsync", "dir", str(tmp_path)) in events[:at]
