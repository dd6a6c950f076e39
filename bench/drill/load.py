"""The load drills: twice the capacity for a fixed time in an open loop (load_drill, and the bound
its p99 must keep, p99_bound), and many small requests in a closed loop for the memory
(soak_drill). tests/reliability/test_load.py runs them smaller."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

from bench.drill.server import MAX_CONCURRENT, MAX_QUEUED, Server
from bench.drill.traffic import (
    Outcome,
    client_for,
    median_latency,
    register_body,
    retrieve_body,
    send,
    tally,
)


def load_drill(
    server: Server,
    path: str = "/register",
    body: dict | None = None,
    seconds: float = 4.0,
    factor: float = 2.0,
    samples: int = 5,
) -> dict:
    """Measure the latency of one request alone, then offer `factor` times the capacity it
    implies (MAX_CONCURRENT / median per second) for `seconds`: a fixed number of requests at
    fixed send times (an open loop), each from its own thread."""
    body = body or register_body()
    with client_for(server) as client:
        median = median_latency(client, path, body, samples)
        capacity = MAX_CONCURRENT / median
        rate = factor * capacity
        n = max(20, round(rate * seconds))
        outcomes: list[Outcome | None] = [None] * n
        start = time.perf_counter() + 0.05

        def one(i: int) -> None:
            delay = start + i / rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            outcomes[i] = send(client, "POST", path, body)

        rss_before = server.rss_kb()
        with ThreadPoolExecutor(min(n, 96)) as pool:
            list(pool.map(one, range(n)))
        elapsed = time.perf_counter() - start
    figures = tally(o for o in outcomes if o is not None)
    return {
        "drill": "load",
        "path": path,
        "single_request_median_s": round(median, 4),
        "capacity_rps": round(capacity, 2),
        "offered_rps": round(rate, 2),
        "duration_s": round(elapsed, 2),
        "served_rps": round(figures["accepted"] / elapsed, 2),
        "p99_bound_s": round(p99_bound(median), 4),
        "rss_before_kb": rss_before,
        "rss_after_kb": server.rss_kb(),
        **figures,
    }


def p99_bound(median: float) -> float:
    """How long an accepted request may take, from the single-request median: it waits behind
    at most MAX_QUEUED + MAX_CONCURRENT others, drained MAX_CONCURRENT at a time, each taking up
    to MAX_CONCURRENT x median while they share the CPU (no speed-up at all from the slots),
    then runs itself likewise; x 2 for the load generator, which runs on the same cores (a
    thread per request, through the GIL), and the scheduler: at 30 ms a request, the client's
    own share took the p99 to 13 medians. Behind an unbounded queue at twice the capacity, the
    latency would grow with the run's length: a 3 s run ends about 1.5 s behind, 45 medians."""
    return 2.0 * (MAX_QUEUED + 2 * MAX_CONCURRENT) * median


def soak_drill(
    server: Server,
    requests: int = 2000,
    warmup: int = 200,
    threads: int = 2,
    body: dict | None = None,
) -> dict:
    """`requests` small /retrieve requests from `threads` threads (a closed loop, within the
    concurrency limit); the server's RSS after `warmup` of them, then every tenth of the rest."""
    body = body or retrieve_body()
    outcomes: list[Outcome] = []
    lock = threading.Lock()

    def run(count: int) -> None:
        remaining = iter(range(count))

        def worker() -> None:
            while True:
                with lock:
                    if next(remaining, None) is None:
                        return
                o = send(client, "POST", "/retrieve", body)
                with lock:
                    outcomes.append(o)

        with ThreadPoolExecutor(threads) as pool:
            for _ in range(threads):
                pool.submit(worker)

    with client_for(server, threads) as client:
        start = time.perf_counter()
        run(warmup)
        rss = [server.rss_kb()]
        rest = requests - warmup
        for step in range(10):
            run(rest * (step + 1) // 10 - rest * step // 10)
            rss.append(server.rss_kb())
        elapsed = time.perf_counter() - start
    growth = rss[-1] - rss[0]
    return {
        "drill": "soak",
        "path": "/retrieve",
        "duration_s": round(elapsed, 2),
        "rss_after_warmup_kb": rss[0],
        "rss_end_kb": rss[-1],
        "rss_peak_kb": max(rss),
        "rss_growth_kb": growth,
        "rss_growth_pct": round(100.0 * growth / rss[0], 2),
        "rss_kb_series": rss,
        **tally(outcomes),
    }
