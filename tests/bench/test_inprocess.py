"""bench/inprocess.py: ours and another method taking turns on each pair, and the encoder time
through the pipeline, with the extractor that serves each category.

No timing is asserted: only counts, keys and sizes."""

import numpy as np
import pytest

from bench.inprocess import time_encoder, time_methods
from bench.pairs import make_pairs
from service.pipeline import Pipeline


def test_methods_take_turns_on_each_pair_and_are_summarised_apart():
    # Side by side: each pair is solved by every method before the next pair, the first method
    # alternating, so that a machine whose speed drifts slows them alike.
    pairs = make_pairs(3, 200)  # chair, table, chair
    calls = []

    def solver(name, turn):
        def solve(pair):
            calls.append((name, pair.cad_id))
            return pair.rot @ turn

        return solve

    off = np.diag([1.0, -1.0, -1.0])  # a half turn about x: the up axis upside down
    out = time_methods({"a": solver("a", np.eye(3)), "b": solver("b", off)}, pairs, 2)
    timed = calls[2:]  # after one warm-up call each
    assert len(timed) == 2 * 2 * len(pairs)
    for step in range(0, len(timed), 2):
        assert {timed[step][0], timed[step + 1][0]} == {"a", "b"}  # both on one pair in turn
        assert timed[step][1] == timed[step + 1][1]
    assert [timed[s][0] for s in range(0, len(timed), 2)] == ["a", "b", "a", "b", "a", "b"]
    assert out["a"]["success_rate"] == 1.0 and out["b"]["success_rate"] == 0.0
    assert out["b"]["median_rre_deg"] == pytest.approx(180.0)
    assert set(out["a"]["median_ms_by_category"]) == {"chair", "table"}


def test_time_encoder_names_the_extractor_of_each_category(settings):
    pipeline = Pipeline.from_settings(settings)
    out = time_encoder(pipeline, ["chair", "table"], sizes=[300, 900], repeats=2)
    assert list(out) == ["chair", "table"]
    for entry in out.values():
        assert entry["extractor"]["name"] == "classical-fpfh"
        assert [r["points"] for r in entry["sizes"]] == [300, 900]
        for r in entry["sizes"]:
            assert r["n"] == 2 and r["median_ms"] > 0 and 0 < r["median_voxels"] <= r["points"]


def test_time_encoder_uses_the_category_s_own_learned_model(per_category_settings):
    pipeline = Pipeline.from_settings(per_category_settings)
    out = time_encoder(pipeline, ["chair", "table"], sizes=[400], repeats=1)
    assert out["chair"]["extractor"]["name"] == pipeline.extractor_for("chair").name
    assert out["chair"]["extractor"]["name"] != "classical-fpfh"
    assert out["table"]["extractor"]["name"] == "classical-fpfh"


def test_ours_and_every_open3d_pipeline_register_the_same_pairs(settings):
    from bench.inprocess import PEERS, compare_in_process
    from bench.pairs import make_pairs
    from service.pipeline import Pipeline

    pipeline = Pipeline.from_settings(settings)
    pairs = [p for p in make_pairs(2, 1500) if p.cad_id in pipeline.category(p.category)]
    out = compare_in_process(pipeline, pairs, repeats=1)
    assert list(out) == ["corsair", *PEERS] == ["corsair", "open3d", "open3d-icp", "fgr-icp"]
    for row in out.values():
        assert row["median_ms"] > 0 and 0 <= row["success_rate"] <= 1
    # The polish can only tighten RANSAC's pose on a resampled model (within a 1.5-voxel fit).
    assert out["open3d-icp"]["median_rre_deg"] <= out["open3d"]["median_rre_deg"] + 0.5
