"""The fleet drills: many robots at once, each a closed loop of registrations sent back to back.

fleet_drill: `clients` threads, each with its own CorsairClient (the SDK: failures retried
within its deadline, with jittered backoff that honours Retry-After), send `requests`
registrations each; every one must succeed. raw_fleet_drill: the same threads with plain httpx
clients and no retries for `seconds`; every answer must be a 2xx or a 503 overloaded with
Retry-After >= 1, and the service's throughput must stay steady. tests/reliability/test_fleet.py
runs both smaller.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Callable

import httpx
from prometheus_client.parser import text_string_to_metric_families

from bench.drill.server import Server
from bench.drill.traffic import Outcome, cloud, register_body, send, tally
from corsair_client import DEFAULT_DEADLINE, APIStatusError, CorsairClient, CorsairError

CLIENTS = 16
POINTS, TOP_K = 2000, 1
WINDOW_S = 1.0  # throughput is counted per window of this many seconds


def fleet_drill(
    server: Server,
    clients: int = CLIENTS,
    requests: int = 200,
    points: int = POINTS,
    deadline: float = DEFAULT_DEADLINE,
) -> dict:
    """`clients` SDK clients x `requests` registrations each, back to back. An Outcome per
    registration: its status (200, or the final error's), and its time including the SDK's
    retries; the 503s the SDK absorbed come from the server's /metrics."""
    xyz = cloud(points)
    _warm_up(server, points)

    def run(client: CorsairClient, record: Callable[[Outcome], None]) -> None:
        for _ in range(requests):
            start = time.perf_counter()
            try:
                client.register(xyz, "chair", top_k=TOP_K, seed=0)
            except CorsairError as exc:
                status = exc.status_code if isinstance(exc, APIStatusError) else None
                error = f"{type(exc).__name__}: {exc}"
                record(Outcome(status, time.perf_counter() - start, error=error))
            else:
                record(Outcome(200, time.perf_counter() - start))

    before = _rejections(server)
    outcomes, done, elapsed = _fleet(
        clients, lambda: CorsairClient(base_url=server.url, deadline=deadline), run
    )
    after = _rejections(server)
    figures = tally(outcomes)  # a final 503 has no retry_after here: it counts as failed
    return {
        "drill": "fleet",
        "path": "/register",
        "clients": clients,
        "requests_per_client": requests,
        "points": points,
        "deadline_s": deadline,
        "duration_s": round(elapsed, 2),
        "served_rps": round(figures["accepted"] / elapsed, 2),
        **_windows(done, elapsed),
        "retried_503": sum(after.values()) - sum(before.values()),
        "displaced": after.get("displaced", 0) - before.get("displaced", 0),
        **figures,
    }


def raw_fleet_drill(
    server: Server, clients: int = CLIENTS, seconds: float = 10.0, points: int = POINTS
) -> dict:
    """`clients` plain httpx clients (no retries: a 503 is an answer, the next request goes at
    once) sending registrations back to back for `seconds`."""
    body = register_body(points, TOP_K)
    _warm_up(server, points)
    stop_at = time.perf_counter() + seconds

    def run(client: httpx.Client, record: Callable[[Outcome], None]) -> None:
        while time.perf_counter() < stop_at:
            record(send(client, "POST", "/register", body))

    outcomes, done, elapsed = _fleet(
        clients, lambda: httpx.Client(base_url=server.url, timeout=120), run
    )
    figures = tally(outcomes)
    waits = [w for w in (_seconds(o.retry_after) for o in outcomes if o.rejected) if w is not None]
    return {
        "drill": "fleet_raw",
        "path": "/register",
        "clients": clients,
        "points": points,
        "duration_s": round(elapsed, 2),
        "served_rps": round(figures["accepted"] / elapsed, 2),
        **_windows(done, elapsed),
        "retry_after_min_s": min(waits, default=None),
        "retry_after_max_s": max(waits, default=None),
        **figures,
    }


def _warm_up(server: Server, points: int) -> None:
    """One registration before the clock starts: the first one of a fresh server loads what
    the later ones find ready."""
    with httpx.Client(base_url=server.url, timeout=120) as client:
        o = send(client, "POST", "/register", register_body(points, TOP_K))
    if not o.accepted:
        raise RuntimeError(f"/register answered {o.status} during the warm-up: {o.body}")


def _fleet(clients, make_client, run) -> tuple[list[Outcome], list[float], float]:
    """Run `run(client, record)` in `clients` threads, each with its own client, all started
    together. The outcomes, the times (from the start) the accepted ones ended, the duration."""
    outcomes: list[Outcome] = []
    done: list[float] = []
    lock = threading.Lock()
    barrier = threading.Barrier(clients + 1)
    start = 0.0

    def record(outcome: Outcome) -> None:
        with lock:
            outcomes.append(outcome)
            if outcome.accepted:
                done.append(time.perf_counter() - start)

    def worker() -> None:
        with make_client() as client:
            barrier.wait()
            run(client, record)

    threads = [threading.Thread(target=worker, daemon=True) for _ in range(clients)]
    for t in threads:
        t.start()
    start = time.perf_counter()
    barrier.wait()
    for t in threads:
        t.join()
    return outcomes, done, time.perf_counter() - start


def _windows(done: list[float], elapsed: float) -> dict:
    """Served requests per WINDOW_S of the run, over its whole windows: min, median, max."""
    whole = int(elapsed // WINDOW_S)
    if whole < 1:
        return {"served_per_window": []}
    counts = [0] * whole
    for t in done:
        if int(t // WINDOW_S) < whole:
            counts[int(t // WINDOW_S)] += 1
    rates = [c / WINDOW_S for c in counts]
    return {
        "served_per_window": counts,
        "served_rps_min": min(rates),
        "served_rps_median": statistics.median(rates),
        "served_rps_max": max(rates),
    }


def _rejections(server: Server) -> dict[str, float]:
    """corsair_rejections_total by reason, from the server's /metrics."""
    text = httpx.get(server.url + "/metrics", timeout=10).text
    return {
        s.labels["reason"]: s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
        if s.name == "corsair_rejections_total"
    }


def _seconds(value: str | None) -> float | None:
    try:
        return float(value) if value is not None else None
    except ValueError:
        return None
