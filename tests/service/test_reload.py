import shutil
import time
from dataclasses import replace

import numpy as np
import pytest
from fastapi.testclient import TestClient

from index.store import CategoryData, write_category
from model.demo import build_generated
from model.shapes import generate
from service.api.main import create_app
from service.features.classical import ClassicalExtractor
from service.pipeline import Pipeline
from service.reload import IndexWatcher
from service.settings import Settings


def _stools(n: int) -> CategoryData:
    """A new category, as another replica would write it: generated chairs renamed."""
    chairs = build_generated("chair", n, ClassicalExtractor(), 2, seed=40, progress=False)
    models = tuple(
        replace(m, category="stool", cad_id=m.cad_id.replace("chair", "stool"))
        for m in chairs.models
    )
    return CategoryData("stool", 2, chairs.extractor, models, chairs.scale)


@pytest.fixture
def index_copy(small_index, tmp_path):
    return shutil.copytree(small_index, tmp_path / "index")


def test_a_write_by_another_process_is_picked_up(index_copy):
    pipeline = Pipeline.from_settings(Settings(index_dir=index_copy))
    watcher = IndexWatcher(pipeline, index_copy, interval_s=1.0)
    assert watcher.check() is False  # nothing changed yet
    write_category(index_copy, _stools(2))
    assert watcher.check() is True
    assert len(pipeline.index.categories["stool"]) == 2
    assert watcher.check() is False


def test_a_broken_write_keeps_the_old_index_serving(index_copy):
    pipeline = Pipeline.from_settings(Settings(index_dir=index_copy))
    watcher = IndexWatcher(pipeline, index_copy, interval_s=1.0)
    (index_copy / "manifest.json").write_text(
        '{"format": 1, "categories": {"chair": {"dir": "gone"}}}'
    )
    before = pipeline.index
    with pytest.raises(FileNotFoundError):
        watcher.check()
    assert pipeline.index is before


def test_the_running_service_reloads_on_its_own(index_copy):
    settings = Settings(index_dir=index_copy, reload_interval_s=0.2)
    with TestClient(create_app(settings)) as client:
        assert "stool" not in client.get("/health").json()["categories"]
        write_category(index_copy, _stools(1))
        deadline = time.monotonic() + 10
        while "stool" not in client.get("/health").json()["categories"]:
            assert time.monotonic() < deadline, "the index was not reloaded within 10 s"
            time.sleep(0.1)
        points = generate("chair", 40).sample(2000, seed=1)
        r = client.post("/retrieve", json={"category": "stool", "points": points.tolist(), "k": 1})
        assert r.status_code == 200 and r.json()["results"][0]["cad_id"] == "demo-stool-0000"
        assert np.isfinite(r.json()["results"][0]["distance"])


def test_a_reload_that_raced_a_local_write_does_not_undo_it(index_copy, monkeypatch):
    from service import reload as reload_module
    from service.library import CadLibrary

    pipeline = Pipeline.from_settings(Settings(index_dir=index_copy))
    library = CadLibrary(pipeline)
    watcher = IndexWatcher(pipeline, index_copy, interval_s=1.0)
    write_category(index_copy, _stools(1))  # another replica's write: the watcher will reload
    real_load = reload_module.CadIndex.load

    def load_then_local_write(path):
        stale = real_load(path)  # the index as it was when the watcher looked
        library.add("late-chair", "chair", generate("chair", 60).sample(2000, seed=1))
        return stale

    monkeypatch.setattr(reload_module.CadIndex, "load", load_then_local_write)
    assert watcher.check() is False  # the manifest moved on while loading: no stale swap
    assert "late-chair" in pipeline.index.categories["chair"]
    monkeypatch.setattr(reload_module.CadIndex, "load", real_load)
    assert watcher.check() is True  # the next tick takes both writes
    assert "late-chair" in pipeline.index.categories["chair"]
    assert "stool" in pipeline.index.categories
