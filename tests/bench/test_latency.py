"""bench/latency.py: the percentiles and per-category medians of measured times."""

import numpy as np

from bench.latency import by_category, latency_summary


def test_latency_summary_gives_the_percentiles_of_the_values():
    values = [float(v) for v in range(1, 101)]  # 1..100 ms
    s = latency_summary(values)
    assert s == {"n": 100, "median_ms": 50.5, "p90_ms": 90.1, "p99_ms": 99.0}


def test_latency_summary_of_nothing_is_nan():
    s = latency_summary([])
    assert s["n"] == 0 and np.isnan(s["median_ms"]) and np.isnan(s["p99_ms"])


def test_medians_by_category_split_the_groups():
    """Chairs and tables take different times; the median over both sits between them."""
    values, cats = [10.0, 11.0, 12.0, 30.0, 31.0, 32.0], ["chair"] * 3 + ["table"] * 3
    assert by_category(values, cats) == {"chair": 11.0, "table": 31.0}
