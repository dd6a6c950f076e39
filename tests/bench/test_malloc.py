"""bench/malloc.py: both memory settings on the same pairs in one process. No timing is
asserted: which rows there are, and that the process keeps our setting at the end."""

import platform
import sys

import pytest

from bench import malloc as bench_malloc
from bench.pairs import make_pairs
from service.pipeline import Pipeline

glibc = pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
    reason="the thresholds compared are glibc's",
)


@glibc
@pytest.mark.parametrize("top_k", [0, 1])
def test_each_category_gets_both_settings_and_their_ratio(settings, top_k, monkeypatch):
    pipeline = Pipeline.from_settings(settings)
    pairs = [p for p in make_pairs(4, 1500) if p.cad_id in pipeline.category(p.category)]
    assert pairs, "the small index holds the first generated models"
    calls = []
    real = bench_malloc.set_thresholds
    monkeypatch.setattr(
        bench_malloc, "set_thresholds", lambda kept: calls.append(kept) or real(kept)
    )
    report = bench_malloc.compare(pipeline, pairs, top_k=top_k, passes=2)
    assert {row[0] for row in report["rows"]} == {p.category for p in pairs}
    for _, ms0, faults0, ms1, faults1, ratio in report["rows"]:
        assert ms0 > 0 and ms1 > 0 and faults0 >= 0 and faults1 >= 0 and ratio > 0
    # Warm-up and 2 passes, each under both settings, the first alternating; ours at the end.
    assert calls == [False, True, True, False, False, True, True]
    assert "| category | glibc's start: ms |" in bench_malloc.markdown(report)


def test_main_refuses_options_out_of_range(small_index):
    for argv in (["--passes", "0"], ["--top-k", "-1"]):
        with pytest.raises(SystemExit):
            bench_malloc.main([*argv, "--index", str(small_index)])
