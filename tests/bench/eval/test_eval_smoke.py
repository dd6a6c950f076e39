"""The whole evaluation on six generated shapes with tiny budgets: every output is written and
every number is in range. Not an accuracy test."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

from bench.eval import run
from bench.eval.data import load_folder, symmetry_summary
from bench.eval.database import build_index, load, pipelines
from bench.eval.methods import features_label
from bench.eval.report import table3_md, timing_md
from bench.eval.tables import FULL
from service.cli import command_line
from service.factories import get_extractors
from service.pipeline import Pipeline
from service.settings import Settings

app = command_line()

TINY = Settings(ransac={"max_iterations": 400, "screen_iterations": 100})


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    kw = {"queries": 1, "database": 2, "settings": TINY, "n_points": 1500}
    result = run(None, out, **kw, open3d_iterations=1000, alignments=2, progress=False)
    return out, result


def test_the_report_json_and_pictures_are_written(report):
    out, result = report
    names = {p.name for p in out.iterdir()}
    assert {"report.md", "results.json", "rre_cdf.png"} <= names
    assert {"alignment_0_chair.png", "alignment_1_table.png"} <= names
    assert all((out / n).stat().st_size > 1000 for n in names if n.endswith(".png"))
    assert json.loads((out / "results.json").read_text())["config"]["queries"] == 1
    text = (out / "report.md").read_text()
    headings = ("Table I", "Table II", "Table III", "paper (their data, learned features")
    for heading in (*headings, "How the wrong poses are wrong"):
        assert heading in text
    assert "| D2 shape distribution (Osada et al. 2002), 20k pairs, 64 bins |" in text


def test_every_method_runs_every_case_and_the_numbers_are_in_range(report):
    _, result = report
    labels = result["config"]["labels"]
    classical = ["open3d", "open3d-icp", "fgr", "fgr-icp"]
    assert list(labels) == [*classical, "nosym", "sym", "sym-icp"]
    assert labels["open3d-icp"] == "Open3D FPFH + RANSAC 1k + ICP"
    assert labels["fgr-icp"] == "Open3D FPFH + FGR + ICP"
    assert result["config"]["features"] == "classical-fpfh"  # every category's extractor
    assert all("ours (classical-fpfh)" in labels[k] for k in labels if k not in classical)
    assert set(result["config"]["extractors"]) == {"chair", "table"}
    # 2 categories x 1 query: 1 Table I case + 2 Table II cases each, 7 methods each.
    assert len(result["records"]) == 2 * 3 * 7
    for r in result["records"]:
        assert r["ms"] > 0
        if r["found"]:
            assert 0 <= r["rre_deg"] <= r["rre_plain_deg"] + 1e-6 <= 180 + 1e-6
            assert r["rte"] >= 0 and r["scd"] >= 0
            assert 0 <= r["up_error_deg"] <= r["rre_plain_deg"] + 1e-4  # a tilt is a rotation
        other = r["rre_other_poses_deg"]  # the best of ours' other_poses; Open3D has none
        assert other is None if r["method"] in classical else other is None or 0 <= other <= 180
        # The truth's fit is measured for the wrong poses only.
        assert (r["scd_truth"] is not None) == (r["found"] and r["rre_deg"] > 15.0)
    for row in result["table1"] + result["table2"]:
        assert all(0 <= v <= 100 for v in [*row["rre_pct"].values(), *row["rte_pct"].values()])
        assert row["median_ms"] > 0
        modes = row["failure_modes"]
        assert modes["wrong"] == modes["tilted"] + modes["turned"] + modes["not_found"]
    for row in result["table3"]:
        assert 0 <= row["precision_at_m_pct"] <= 100 and row["top1_cd"] >= 0


def test_table3_has_ours_and_d2_on_the_same_queries(report):
    _, result = report
    rows = {(r["category"], r["kind"], r["method"]): r for r in result["table3"]}
    # 2 categories x (full shape, partial view) x (ours, D2)
    assert len(rows) == len(result["table3"]) == 2 * 2 * 2
    assert {method for _, _, method in rows} == {"ours", "d2"}
    for row in rows.values():
        assert 0 <= row["precision_at_m_pct"] <= 100 and row["top1_cd"] >= 0
        assert row["chance_precision_at_m_pct"] == 50.0  # M = 1 of 2
    for method in ("ours", "d2"):
        queries = {(r["category"], r["query"], r["kind"]) for r in result["retrievals"]
                   if r["method"] == method}  # fmt: skip
        assert len(queries) == 4
    assert result["config"]["d2"]["pairs"] == 20_000 and result["config"]["d2"]["bins"] == 64
    assert result["config"]["retrieval_labels"]["ours"] == "ours (classical-fpfh, re-ranked)"


def test_the_report_reads_a_results_json_from_before_d2():
    row = {"category": "chair", "kind": FULL, "n": 1, "m": 1, "precision_at_m_pct": 100.0,
           "top1_cd": 0.0, "top1_is_gt_pct": 100.0, "chance_precision_at_m_pct": 50.0,
           "chance_top1_cd": 0.1, "median_ms": 1.0}  # fmt: skip
    old = {"config": {"features": "classical-fpfh", "labels": {}}, "records": [],
           "table1": [{"category": "chair"}], "table3": [row],
           "retrievals": [{"ms": 3.0}]}  # fmt: skip
    text = "\n".join(table3_md(old) + timing_md(old))
    assert "| ours (classical-fpfh), every variant | full shape, random pose | 100.0 |" in text
    assert "D2" not in text and "median 3 ms" in text


def test_a_pointflow_layout_with_train_and_test_folders_is_read(tmp_path):
    rng = np.random.default_rng(0)
    for split, names in (("train", ["a", "c", "e"]), ("test", ["b", "d"])):
        folder = tmp_path / "03001627" / split
        folder.mkdir(parents=True)
        for name in names:
            np.save(folder / f"{name}.npy", rng.normal(size=(500, 3)).astype(np.float32))
    (chairs,) = load_folder(tmp_path, 3, 2, symmetry="assumed")
    assert chairs.category == "chair"
    assert [s.shape_id for s in chairs.database] == ["a", "b", "c"]
    assert [s.shape_id for s in chairs.queries] == ["d", "e"]


def test_queries_are_never_in_the_database(tmp_path):
    folder = tmp_path / "03001627"
    folder.mkdir()
    for i in range(5):
        np.save(folder / f"shape{i}.npy", np.random.default_rng(i).uniform(size=(100, 3)))
    (split,) = load_folder(tmp_path, n_database=3, n_queries=2, symmetry="assumed")
    assert split.category == "chair"
    assert [s.shape_id for s in split.database] == ["shape0", "shape1", "shape2"]
    assert [s.shape_id for s in split.queries] == ["shape3", "shape4"]
    with pytest.raises(ValueError, match="disjoint"):
        load_folder(tmp_path, n_database=4, n_queries=2, symmetry="assumed")
    # 100 points are too few to detect a symmetry: the category's is assumed, and said.
    (split,) = load_folder(tmp_path, n_database=3, n_queries=2)
    assert {s.rotation_order for s in split.database} == {1}
    assert symmetry_summary(split) == "assumed for the category (too few points to detect)"
    with pytest.raises(ValueError, match="symmetry must be one of detected, assumed"):
        load_folder(tmp_path, n_database=3, n_queries=2, symmetry="none")


def test_detected_symmetry_is_per_shape_and_assumed_is_per_category(tmp_path):
    folder = tmp_path / "04379243"
    folder.mkdir()
    rng = np.random.default_rng(0)
    # The tops of a square table (quarter turns) and of a long one (a half turn only).
    np.save(folder / "a_square.npy", rng.uniform([-0.5, 0, -0.5], [0.5, 0.05, 0.5], (4000, 3)))
    np.save(folder / "b_long.npy", rng.uniform([-0.5, 0, -0.25], [0.5, 0.05, 0.25], (4000, 3)))
    (split,) = load_folder(tmp_path, n_database=1, n_queries=1)
    assert (split.database[0].rotation_order, split.queries[0].rotation_order) == (4, 2)
    assert split.database[0].symmetry_source == "detected per shape"
    (split,) = load_folder(tmp_path, n_database=1, n_queries=1, symmetry="assumed")
    assert (split.database[0].rotation_order, split.queries[0].rotation_order) == (2, 2)
    np.save(folder / "c_sparse.npy", rng.uniform(size=(500, 3)))  # too few points to detect
    (split,) = load_folder(tmp_path, n_database=2, n_queries=1)
    assert symmetry_summary(split) == (
        "detected per shape for 2, assumed for the category (too few points to detect) for 1"
    )


def test_the_cli_runs_one_method_and_rejects_unknown_ones(tmp_path, monkeypatch):
    monkeypatch.setenv("CORSAIR_RANSAC__MAX_ITERATIONS", "300")
    monkeypatch.setenv("CORSAIR_RANSAC__SCREEN_ITERATIONS", "100")
    base = ["eval", "--data", "generated", "--queries", "1", "--database", "2"]
    r = CliRunner().invoke(app, [*base, "--methods", "sym", "--out", str(tmp_path), "--gravity"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "report.md").is_file()
    assert json.loads((tmp_path / "results.json").read_text())["config"]["gravity"] is True
    r = CliRunner().invoke(app, [*base, "--methods", "magic", "--out", str(tmp_path / "x")])
    assert r.exit_code == 1
    assert "unknown methods ['magic']" in r.output


def test_the_label_names_each_categorys_extractor_when_they_differ():
    names = {"chair": "learned-resunet", "table": "classical-fpfh"}
    pipeline = SimpleNamespace(
        extractor_for=lambda c: SimpleNamespace(name=names.get(c, "classical-fpfh")),
        extractors=SimpleNamespace(default=SimpleNamespace(name="classical-fpfh")),
    )
    assert features_label(pipeline, ["table", "chair"]) == (
        "chair learned-resunet, table classical-fpfh"
    )
    assert features_label(pipeline, ["table"]) == "classical-fpfh"


def test_each_split_is_indexed_and_served_by_its_categorys_extractor(chair_model, tmp_path):
    settings = Settings(features={"models": {"chair": chair_model}})
    extractors = get_extractors(settings)
    index = build_index(load(None, 2, 1, seed=0), extractors, settings, tmp_path)
    assert index.categories["chair"].extractor["name"] == "learned-resunet-small"
    assert index.categories["table"].extractor["name"] == "classical-fpfh"
    with_sym, without_sym = pipelines(index, extractors, settings)  # checks every category
    assert with_sym.extractor_for("chair") is without_sym.extractor_for("chair")
    assert features_label(with_sym, ["chair", "table"]) == (
        "chair learned-resunet-small, table classical-fpfh"
    )


def test_with_gravity_ours_gets_each_querys_true_up_and_the_report_says_so(tmp_path, monkeypatch):
    seen = []
    original = Pipeline.register

    def spy(self, points, category, cad_id=None, **kw):
        seen.append(kw.get("up"))
        return original(self, points, category, cad_id, **kw)

    monkeypatch.setattr(Pipeline, "register", spy)
    kw = {"queries": 1, "database": 2, "settings": TINY, "n_points": 1500}
    result = run(None, tmp_path, **kw, methods=("sym-icp",), alignments=0, progress=False,
                 gravity=True)  # fmt: skip
    assert result["config"]["gravity"] is True
    assert seen and all(u is not None and np.isclose(np.linalg.norm(u), 1.0) for u in seen)
    assert "Gravity known" in (tmp_path / "report.md").read_text()
