"""Settings: the per-category learned models, found in the shipped folder or set by variable."""

import json
from pathlib import Path

import pytest

import service.settings
from service.settings import Settings, shipped_models


def _export_stub(folder: Path, name: str, manifest: bool = True) -> Path:
    """An .onnx of `corsair export`'s naming (discovery looks only at the file names)."""
    folder.mkdir(parents=True, exist_ok=True)
    onnx = folder / f"{name}.onnx"
    onnx.write_bytes(b"onnx")
    if manifest:
        (folder / f"{name}.manifest.json").write_text("{}")
    return onnx


def test_every_onnx_with_its_manifest_is_a_category_and_one_without_is_ignored(tmp_path):
    chair, table = _export_stub(tmp_path, "chair"), _export_stub(tmp_path, "table")
    _export_stub(tmp_path, "half-written", manifest=False)
    (tmp_path / "notes.txt").write_text("not a model")
    assert shipped_models(tmp_path) == {"chair": chair, "table": table}


def test_no_folder_means_no_models(tmp_path):
    assert shipped_models(tmp_path / "missing") == {}


def test_the_default_is_what_the_shipped_folder_holds(tmp_path, monkeypatch):
    monkeypatch.delenv("CORSAIR_FEATURES__MODELS")  # tests/conftest.py turns them off
    monkeypatch.setattr(service.settings, "ARTIFACTS", tmp_path)
    assert Settings().features.models == {}
    chair = _export_stub(tmp_path, "chair")
    assert Settings().features.models == {"chair": chair}  # looked up per Settings, not cached
    monkeypatch.undo()
    repo = Path(service.__file__).resolve().parents[1]
    artifacts = service.settings.ARTIFACTS
    assert artifacts == repo / "model" / "artifacts"  # beside service/


def test_the_variable_turns_them_off_or_names_them(tmp_path, monkeypatch):
    monkeypatch.setattr(service.settings, "ARTIFACTS", tmp_path)
    _export_stub(tmp_path, "chair")
    monkeypatch.setenv("CORSAIR_FEATURES__MODELS", "{}")
    assert Settings().features.models == {}
    monkeypatch.setenv("CORSAIR_FEATURES__MODELS", json.dumps({"chair": "/x/chair.onnx"}))
    assert Settings().features.models == {"chair": Path("/x/chair.onnx")}
    assert Settings().features.backend == "classical-fpfh"  # for every other category


def test_a_models_value_that_is_not_a_mapping_fails_at_start_up(monkeypatch):
    monkeypatch.setenv("CORSAIR_FEATURES__MODELS", '["chair.onnx"]')
    with pytest.raises(ValueError, match="models"):
        Settings()
