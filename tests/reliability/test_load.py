"""Load on a real `corsair serve` over loopback: about twice its capacity for a fixed time, then
a closed-loop run of small requests for memory. `corsair drill` (bench/drill/) runs the same drills
longer (`make drill`); docs/reliability.md has its figures."""

import pytest

from bench.drill.load import load_drill, p99_bound, soak_drill

pytestmark = pytest.mark.slow
LOAD_SECONDS = 3.0
SOAK_REQUESTS, SOAK_WARMUP = 250, 80
# RSS may settle a little after the warm-up (allocator arenas, caches): a leak of even a few
# KiB per request would pass this over 170 requests only if it were under ~48 KiB each.
RSS_TOLERANCE_KB = 8 * 1024


def test_twice_the_capacity_is_served_or_refused_with_retry_after(server):
    r = load_drill(server, seconds=LOAD_SECONDS, factor=2.0)
    assert r["server_errors"] == 0 and r["failed"] == 0 and r["lost"] == 0, (r, server.tail())
    assert r["accepted"] + r["rejected"] == r["tried"]
    assert r["rejected"] > 0, r  # the overload was real: the queue filled
    assert r["accepted"] >= 5, r  # and the service kept serving through it
    # Bounded by the queue's length, relative to one request alone (p99_bound): 16 x.
    assert r["p99_s"] <= p99_bound(r["single_request_median_s"]), r


def test_memory_does_not_grow_over_many_requests(server):
    r = soak_drill(server, requests=SOAK_REQUESTS, warmup=SOAK_WARMUP, threads=2)
    assert r["accepted"] == r["tried"] == SOAK_REQUESTS, r
    assert r["rss_end_kb"] <= r["rss_after_warmup_kb"] * 1.05 + RSS_TOLERANCE_KB, r
