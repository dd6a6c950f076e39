"""A fleet of robots at once on a real `corsair serve` over loopback: 16 SDK clients, each its
own CorsairClient, registering back to back lose no request to overload; 16 raw httpx clients
without retries see only 2xx and 503 with Retry-After. `corsair drill` (bench/drill/fleet.py)
runs the same drills longer (`make drill`); docs/reliability.md has its figures. No timing is
asserted: the machine may be shared."""

import pytest

from bench.drill.fleet import fleet_drill, raw_fleet_drill
from bench.drill.server import MAX_CONCURRENT, MAX_QUEUED

pytestmark = pytest.mark.slow
CLIENTS, REQUESTS = 16, 3
RAW_SECONDS = 3.0
# The drill keeps the SDK's default deadline (30 s); here it is longer, so that a machine
# loaded by other jobs does not turn a slow run into a failure: the test is about every request
# being served, not how fast.
DEADLINE_S = 120.0


def test_sdk_clients_lose_no_request_to_overload(server):
    r = fleet_drill(server, clients=CLIENTS, requests=REQUESTS, deadline=DEADLINE_S)
    assert r["tried"] == r["accepted"] == CLIENTS * REQUESTS, (r, server.tail())
    assert r["failed"] == r["lost"] == r["server_errors"] == 0, r
    # 16 clients against 2 running + 4 queued: the service did shed, and the SDK retried.
    assert CLIENTS > MAX_CONCURRENT + MAX_QUEUED and r["retried_503"] > 0, r
    assert r["p50_s"] <= r["p99_s"], r


def test_raw_clients_see_only_2xx_or_503_with_retry_after(server):
    r = raw_fleet_drill(server, clients=CLIENTS, seconds=RAW_SECONDS)
    assert r["failed"] == r["lost"] == r["server_errors"] == 0, (r, server.tail())
    assert r["accepted"] + r["rejected"] == r["tried"], r
    assert set(r["statuses"]) <= {"200", "503"}, r
    assert r["rejected"] > 0 and r["accepted"] > 0, r  # overloaded, and still serving
    assert r["retry_after_min_s"] >= 1, r
