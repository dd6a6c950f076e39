"""The drills' requests and their figures: the bodies (a generated chair's points), one request
sent and timed (send: an Outcome, never an exception), and tally: tried, accepted, rejected (503
with Retry-After), failed and lost, and the accepted requests' latency."""

from __future__ import annotations

import statistics
import time
from collections.abc import Iterable
from dataclasses import dataclass

import httpx
import numpy as np

from bench.drill.server import Server
from model.shapes import generate
from service.api.points import encode_points


def cloud(n: int, seed: int = 1, shape: int = 3) -> np.ndarray:
    return generate("chair", shape).sample(n, seed=seed)


def retrieve_body(n: int = 500) -> dict:
    return {"category": "chair", "points": encode_points(cloud(n)), "k": 3}


def register_body(n: int = 2000, top_k: int = 1) -> dict:
    return {"category": "chair", "points": encode_points(cloud(n)), "top_k": top_k, "seed": 0}


@dataclass
class Outcome:
    status: int | None  # None: no answer (connection refused or reset, timeout)
    seconds: float
    retry_after: str | None = None
    body: dict | None = None
    error: str = ""

    @property
    def accepted(self) -> bool:
        return self.status is not None and 200 <= self.status < 300

    @property
    def rejected(self) -> bool:
        """Refused as it must be under overload: 503 with Retry-After."""
        return self.status == 503 and self.retry_after is not None


def send(client: httpx.Client, method: str, path: str, body: dict | None = None) -> Outcome:
    start = time.perf_counter()
    try:
        r = client.request(method, path, json=body)
    except httpx.HTTPError as exc:
        return Outcome(None, time.perf_counter() - start, error=f"{type(exc).__name__}: {exc}")
    seconds = time.perf_counter() - start
    try:
        payload = r.json()
    except ValueError:
        payload = None
    return Outcome(r.status_code, seconds, r.headers.get("Retry-After"), payload)


def tally(outcomes: Iterable[Outcome]) -> dict:
    """tried / accepted / rejected / failed / lost, the statuses seen and accepted latencies."""
    outcomes = list(outcomes)
    accepted = sorted(o.seconds for o in outcomes if o.accepted)
    statuses: dict[str, int] = {}
    for o in outcomes:
        key = "no answer" if o.status is None else str(o.status)
        statuses[key] = statuses.get(key, 0) + 1
    figures = {
        "tried": len(outcomes),
        "accepted": len(accepted),
        "rejected": sum(o.rejected for o in outcomes),
        "failed": sum(o.status is not None and not o.accepted and not o.rejected for o in outcomes),
        "lost": sum(o.status is None for o in outcomes),
        "server_errors": sum(o.status is not None and o.status >= 500 and not o.rejected
                             for o in outcomes),
        "statuses": dict(sorted(statuses.items())),
    }  # fmt: skip
    if accepted:
        figures["p50_s"] = round(quantile(accepted, 0.50), 4)
        figures["p99_s"] = round(quantile(accepted, 0.99), 4)
        figures["max_s"] = round(accepted[-1], 4)
    errors = sorted({o.error for o in outcomes if o.error})
    if errors:
        figures["errors"] = errors[:5]
    return figures


def quantile(sorted_values: list[float], q: float) -> float:
    """The q-quantile, nearest rank (p99 of 50 values is the largest)."""
    rank = max(1, int(np.ceil(q * len(sorted_values))))
    return sorted_values[rank - 1]


def client_for(server: Server, connections: int = 64) -> httpx.Client:
    limits = httpx.Limits(max_connections=connections, max_keepalive_connections=connections)
    return httpx.Client(base_url=server.url, timeout=120, limits=limits)


def median_latency(client: httpx.Client, path: str, body: dict, samples: int = 5) -> float:
    """Median seconds of `samples` sequential requests, after one warm-up request."""
    times = []
    for i in range(samples + 1):
        o = send(client, "POST", path, body)
        if not o.accepted:
            raise RuntimeError(f"{path} answered {o.status} during the measurement: {o.body}")
        if i:
            times.append(o.seconds)
    return statistics.median(times)
