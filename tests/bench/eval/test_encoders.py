"""corsair eval --encoders: another folder's encoders scored, and the report's warning when an
encoder was fit on every shape of its category (the shipped final fit)."""

from pathlib import Path

import pytest

from bench.cli import _with_encoders
from bench.eval.report import _seen_queries

SPLIT = Path(__file__).resolve().parents[3] / "model" / "artifacts" / "split"


def test_the_split_folder_serves_both_categories_with_its_own_encoders():
    settings = _with_encoders(SPLIT)
    assert settings.features.models == {c: SPLIT / f"{c}.onnx" for c in ("chair", "table")}


def test_a_folder_without_encoders_is_refused(tmp_path):
    with pytest.raises(ValueError, match="holds no CATEGORY.onnx"):
        _with_encoders(tmp_path)


def test_the_report_warns_only_about_encoders_fit_on_every_shape():
    extractors = {
        "chair": {"training": {"data": {"final_fit": True}}},
        "table": {"training": {"data": {"final_fit": False}}},
        "sofa": {"name": "classical-fpfh"},  # no training section
    }
    lines = _seen_queries(extractors)
    assert len(lines) == 2 and "the chair encoder(s)" in lines[1] and "table" not in lines[1]
    assert _seen_queries({"table": extractors["table"], "sofa": extractors["sofa"]}) == []
