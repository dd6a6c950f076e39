"""The summaries of measured times, in ms: a percentile, n / median / p90 / p99, and the median
per category."""

from collections.abc import Sequence

import numpy as np


def percentile_ms(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0-100) of values in ms, rounded to 0.1 ms."""
    return round(float(np.percentile(values, q)), 1) if len(values) else float("nan")


def latency_summary(values_ms: Sequence[float]) -> dict:
    """n, median, p90 and p99 of latencies in ms (NaN when there are none). With few values the
    upper percentiles interpolate between the largest ones: p99 of 8 is nearly the maximum."""
    return {
        "n": len(values_ms),
        "median_ms": percentile_ms(values_ms, 50),
        "p90_ms": percentile_ms(values_ms, 90),
        "p99_ms": percentile_ms(values_ms, 99),
    }


def by_category(values: Sequence[float], categories: Sequence[str]) -> dict[str, float]:
    """The median of the values of each category. Chairs and tables take different times, so
    the median over both lands between the two groups and moves more than either."""
    return {
        c: percentile_ms([v for v, k in zip(values, categories, strict=True) if k == c], 50)
        for c in sorted(set(categories))
    }
