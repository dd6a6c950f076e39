"""bench/memory.py: the slope per 1,000 models, a process's memory, the synthetic indexes of the
memory measurement, a server per size, and what each prepared model keeps.

No timing is asserted: only counts, keys and sizes."""

import json
import os

import numpy as np
import pytest

from bench.memory import (
    measure_memory,
    measure_prepared,
    process_memory_kib,
    slope_per_1k,
    synthetic_index,
)
from bench.report import markdown_memory
from index.store import CadIndex, read_category
from service.pipeline import Pipeline
from service.settings import Settings


def test_slope_per_1k_models():
    assert slope_per_1k([0, 1000], [100.0, 250.0]) == pytest.approx(150.0)
    # least squares over three sizes: 100 + 0.14 MiB a model, with noise that cancels out
    assert slope_per_1k([0, 1000, 2000], [101.0, 238.0, 381.0]) == pytest.approx(140.0)
    assert slope_per_1k([0, 200], [50.0, 50.0]) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("models, values", [([1000], [1.0]), ([5, 5], [1.0, 2.0]), ([0, 1], [1])])
def test_slope_per_1k_needs_two_distinct_sizes(models, values):
    with pytest.raises(ValueError):
        slope_per_1k(models, values)


def test_process_memory_of_this_process():

    mem = process_memory_kib(os.getpid())
    assert 0 < mem["rss_kib"] <= mem["hwm_kib"]


def test_synthetic_index_copies_the_template_s_sizes_and_features(small_index, tmp_path):
    nbytes = synthetic_index(small_index, tmp_path / "n11", 11)
    index = CadIndex.load(tmp_path / "n11")
    assert {k: len(v) for k, v in index.categories.items()} == {"chair": 6, "table": 5}
    total = 0
    for name, cat in index.categories.items():
        template = read_category(small_index, name)
        assert cat.extractor == template.extractor and cat.scale == template.scale
        assert cat.symmetry_classes == template.symmetry_classes
        for j, cad_id in enumerate(cat.cad_ids):
            m, src = cat.get(cad_id), template.models[j % len(template.models)]
            assert m.xyz.shape == src.xyz.shape and m.local.shape == src.local.shape
            assert m.xyz.dtype == m.local.dtype == np.float32
            assert np.allclose(m.xyz, src.xyz, atol=1e-3) and not np.array_equal(m.xyz, src.xyz)
            total += m.xyz.nbytes + m.local.nbytes + m.global_.nbytes
    assert nbytes == total
    # and the service with the template's settings serves it
    Pipeline.from_settings(Settings(index_dir=tmp_path / "n11"))


def test_synthetic_index_of_no_models_has_no_categories(small_index, tmp_path):
    assert synthetic_index(small_index, tmp_path / "n0", 0) == 0
    assert json.loads((tmp_path / "n0" / "manifest.json").read_text())["categories"] == {}
    assert CadIndex.load(tmp_path / "n0").categories == {}


@pytest.mark.slow
def test_measure_memory_serves_each_size_and_reports_the_slope(small_index):
    m = measure_memory(small_index, [0, 40])
    assert [r["models"] for r in m["rows"]] == [0, 40]
    assert all(0 < r["rss_mib"] <= r["hwm_mib"] for r in m["rows"])
    assert m["rows"][0]["arrays_mib"] == 0 < m["rows"][1]["arrays_mib"]
    assert m["arrays_mib_per_1k_models"] == pytest.approx(
        1000 / 40 * m["rows"][1]["arrays_mib"], rel=0.01
    )
    assert "RSS" in m["method"] and np.isfinite(m["rss_mib_per_1k_models"])


def test_measure_prepared_counts_every_model_and_fills_the_engine_caches(settings):
    pipeline = Pipeline.from_settings(settings)
    out = measure_prepared(pipeline)
    assert out["models"] == 16  # 8 chairs + 8 tables of the small index
    assert out["field_kib_median"] > 1 and out["traced_kib_per_model"] > out["field_kib_median"]
    assert len(pipeline.engine.geometry) == 16
    text = "\n".join(markdown_memory({"memory": _MEMORY, "prepared": out}))
    assert f"{out['traced_kib_per_model']} KiB per model traced over the 16 models" in text


_MEMORY = {
    "method": "m", "rows": [], "rss_mib_per_1k_models": 1.0, "hwm_mib_per_1k_models": 1.0,
    "arrays_mib_per_1k_models": 1.0,
}  # fmt: skip
