"""bench/ab.py: two pipelines registering the same pairs in turn. No timing is asserted:
only which rows there are, and that one version against itself gives the same answers."""

import pytest

from bench import ab as bench_ab
from bench.pairs import make_pairs
from service.pipeline import Pipeline


@pytest.mark.parametrize("top_k", [0, 1])
def test_two_versions_register_every_pair_in_turn_and_each_stage_is_compared(settings, top_k):
    base, new = Pipeline.from_settings(settings), Pipeline.from_settings(settings)
    pairs = [p for p in make_pairs(4, 1500) if p.cad_id in base.category(p.category)]
    assert pairs, "the small index holds the first generated models"
    report = bench_ab.compare(base, new, pairs, top_k=top_k, passes=1)
    stages = {(category, stage) for category, stage, *_ in report["rows"]}
    for category in {p.category for p in pairs}:
        assert {(category, s) for s in ("encode", "match", "ransac", "verify", "wall")} <= stages
    assert all(b > 0 and n > 0 and ratio > 0 for *_, b, n, ratio in report["rows"])
    # The same code and seed on both sides: the same answers.
    assert report["largest_pose_difference"] == 0.0 and report["other_model"] == 0
    text = bench_ab.markdown(report, "HEAD", top_k, 1, len(pairs))
    assert "| category | stage | base ms | new ms |" in text


@pytest.mark.parametrize(
    "argv", [["--base", "HEAD", "--passes", "0"], ["--base", "HEAD", "--top-k", "-1"]]
)
def test_main_refuses_options_out_of_range(argv, small_index):
    with pytest.raises(SystemExit):
        bench_ab.main([*argv, "--index", str(small_index)])


def test_main_needs_an_index(tmp_path):
    with pytest.raises(SystemExit):
        bench_ab.main(["--base", "HEAD", "--index", str(tmp_path)])


def test_upright_pairs_are_turned_about_up_only_and_registered_with_it(settings):
    import numpy as np

    pairs = make_pairs(2, 1500)
    for pair, up_pair in zip(pairs, bench_ab.upright(pairs), strict=True):
        np.testing.assert_allclose(up_pair.rot @ bench_ab.UP, bench_ab.UP, atol=1e-12)
        cad_frame = (pair.query.astype(np.float64) - pair.trans) @ pair.rot
        posed = cad_frame @ up_pair.rot.T + up_pair.trans
        np.testing.assert_allclose(up_pair.query, posed, atol=1e-5)
    pipe = Pipeline.from_settings(settings)
    ours = [p for p in bench_ab.upright(pairs) if p.cad_id in pipe.category(p.category)]
    report = bench_ab.compare(pipe, pipe, ours, top_k=0, passes=1, up=bench_ab.UP)
    assert report["largest_pose_difference"] == 0.0 and report["other_model"] == 0
    assert "upright queries" in bench_ab.markdown(report, "HEAD", 0, 1, len(ours), up=True)
