"""The category's typical size behind the query-size warning (service/quality.py): the median
over a bounded sample, computed once per lineage of delta snapshots, never every model's
arrays."""

import numpy as np

from index.store import CadModel, CategoryData, CategoryIndex
from service import quality

EXTRACTOR = {"name": "fpfh", "version": 1, "voxel_size": 0.03}


def _category(n: int, size=lambda i: 1.0) -> CategoryIndex:
    rng = np.random.default_rng(0)
    local = np.zeros((8, 4), np.float32)
    models = tuple(
        CadModel(
            f"m{i:04d}",
            "chair",
            "test",
            (rng.random((8, 3)) * size(i)).astype(np.float32),
            local,
            rng.normal(size=6).astype(np.float32),
        )  # fmt: skip
        for i in range(n)
    )
    return CategoryIndex(CategoryData("chair", 2, EXTRACTOR, models, 1.0))


def _counting(monkeypatch) -> list:
    calls = []
    real = quality.bbox_diagonal

    def counted(xyz):
        calls.append(1)
        return real(xyz)

    monkeypatch.setattr(quality, "bbox_diagonal", counted)
    return calls


def test_a_small_category_takes_every_model(monkeypatch):
    calls = _counting(monkeypatch)
    cat = _category(50, size=lambda i: 1.0 + i)
    expected = np.median([np.linalg.norm(np.ptp(cat.get(i).xyz, axis=0)) for i in cat.cad_ids])
    assert quality.catalog_diagonal(cat) == float(expected)
    assert len(calls) == 50


def test_a_large_category_reads_a_sample_once_per_lineage(monkeypatch):
    calls = _counting(monkeypatch)
    cat = _category(1000, size=lambda i: 1.0 + (i % 7))
    first = quality.catalog_diagonal(cat)
    assert len(calls) == quality.DIAGONAL_SAMPLE
    # A delta's snapshot shares the value; a size moved by more than DIAGONAL_DRIFT recomputes.
    bigger = cat.with_model(cat.get("m0000").with_version(2))
    assert quality.catalog_diagonal(bigger) == first and len(calls) == quality.DIAGONAL_SAMPLE
    for i in range(150):
        m = cat.get(f"m{i:04d}")
        bigger = bigger.with_model(CadModel(f"n{i}", "chair", "test", m.xyz * 10, m.local,
                                            m.global_))  # fmt: skip
    assert quality.catalog_diagonal(bigger) > first
    assert len(calls) == 2 * quality.DIAGONAL_SAMPLE
