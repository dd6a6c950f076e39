"""Settings: the per-category learned models, found in the shipped folder or set by variable;
the allowed origins and which endpoints the API key guards."""

import json
from pathlib import Path

import pytest

import service.settings
from service.settings import Settings, normal_origin, shipped_models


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


@pytest.mark.parametrize(
    "text,origin",
    [
        ("https://robot.example", "https://robot.example"),
        ("HTTP://Robot.Example:80", "http://robot.example"),  # the scheme's default port
        ("https://robot.example:443/", "https://robot.example"),
        ("http://localhost:8080", "http://localhost:8080"),
        ("http://[::1]:8000", "http://[::1]:8000"),
        ("null", None),
        ("robot.example", None),
        ("ftp://robot.example", None),
        ("https://robot.example/docs", None),
        ("https://user@robot.example", None),
        ("http://robot.example:99999", None),
    ],
)
def test_an_origin_is_scheme_host_and_port(text, origin):
    assert normal_origin(text) == origin


@pytest.mark.parametrize(
    "value",
    ["https://a.example, http://b.example:8080", '["https://a.example", "http://B.example:8080"]'],
)
def test_allowed_origins_are_a_json_list_or_comma_separated(monkeypatch, value):
    monkeypatch.setenv("CORSAIR_ALLOWED_ORIGINS", value)
    assert Settings().allowed_origins == ["https://a.example", "http://b.example:8080"]


def test_allowed_origins_default_to_none_and_refuse_a_non_origin(monkeypatch):
    assert Settings().allowed_origins == []
    monkeypatch.setenv("CORSAIR_ALLOWED_ORIGINS", "https://a.example/path")
    with pytest.raises(ValueError, match="is not a web origin: use scheme://host"):
        Settings()


SCOPES = ("writes", "models", "all", "metrics")


@pytest.mark.parametrize(
    "settings,needs_key",
    [
        ({}, (False, False, False, False)),  # no key: nothing is guarded
        ({"api_key": "k"}, (True, False, False, False)),
        ({"api_key": "k", "protect_reads": True}, (True, True, False, False)),  # as before
        ({"api_key": "k", "protect": "models"}, (True, True, False, False)),
        ({"api_key": "k", "protect": "all"}, (True, True, True, True)),
        ({"api_key": "k", "protect": "all", "protect_metrics": False}, (True, True, True, False)),
        ({"api_key": "k", "protect_metrics": True}, (True, False, False, True)),
        ({"api_key": "k", "protect": "all", "protect_reads": True}, (True, True, True, True)),
    ],
)
def test_which_endpoints_need_the_key(settings, needs_key):
    config = Settings(**settings)
    assert tuple(config.key_required(scope) for scope in SCOPES) == needs_key


@pytest.mark.parametrize("settings", [{"protect": "all"}, {"protect": "models"},
                                      {"protect_metrics": True}])  # fmt: skip
def test_protection_without_a_key_fails_at_start_up(settings):
    with pytest.raises(ValueError, match="but no CORSAIR_API_KEY is set"):
        Settings(**settings)


def test_protect_reads_without_a_key_still_starts():
    """CORSAIR_PROTECT_READS predates the check: it is kept as it was (no key, no effect)."""
    assert not Settings(protect_reads=True).key_required("models")
