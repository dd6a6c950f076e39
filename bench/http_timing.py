"""HTTP latency of a served index: sequential requests from one client (with the server's own
timing_ms per stage, and the retrieval hits), and a bounded load of concurrent clients that never
retry (the 503s of the admission limit counted apart).

The HTTP overhead of a request is its client wall time minus the server's own `timing_ms`
total: the transport, the framework, parsing the body and encoding the answer. Run as
``python -m bench.http_timing --urls URL_A,URL_B`` it compares the overhead of two running
servers (two revisions, say), their requests alternating in a random order so that the
machine's drift hits both alike."""

import argparse
import json
import random
import statistics
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

from bench.latency import by_category, latency_summary, percentile_ms
from bench.pairs import Pair, make_pairs
from service.api.points import encode_points

REQUEST_TIMEOUT_S = 120.0
STAGES = ("encode", "retrieve", "rerank", "match", "ransac", "verify", "refine")  # timing_ms keys
LOAD_CLIENTS = (1, 2, 4)  # concurrent clients of the bounded load
LOAD_REQUESTS = 8  # requests per client and endpoint
LOAD_ENDPOINTS = ("POST /retrieve (k=5)", "POST /register (default top_k=3)")  # of _bodies
JSON_LISTS = "POST /register (default top_k=3), points as JSON lists"


def _bodies(pair: Pair) -> dict[str, tuple[str, bytes]]:
    """Each benchmarked request of one pair, as (path, JSON body), serialised once up front so
    that client-side encoding stays out of the timings. The points go as the Python client
    sends an array (base64 float32, service/api/points.py); one more request sends them as
    nested JSON lists, the form of a client without it, which the server takes longer to parse
    (JSON_LISTS)."""
    base = {"category": pair.category, "points": encode_points(pair.query)}
    lists = {"category": pair.category, "points": pair.query.tolist()}
    return {
        "POST /retrieve (k=5)": ("/retrieve", json.dumps({**base, "k": 5}).encode()),
        "POST /register (top_k=1)": ("/register", json.dumps({**base, "top_k": 1}).encode()),
        "POST /register (default top_k=3)": ("/register", json.dumps(base).encode()),
        "POST /register (cad_id)": (
            "/register",
            json.dumps({**base, "cad_id": pair.cad_id}).encode(),
        ),
        JSON_LISTS: ("/register", json.dumps(lists).encode()),
    }


def time_http(url: str, pairs: list[Pair], repeats: int) -> tuple[dict, dict]:
    """Sequential requests from one client. Returns (per-endpoint latency ms and server timing_ms
    medians, retrieval hits: top-1 and top-5 counts of the true model)."""
    import httpx

    bodies = [_bodies(p) for p in pairs]
    wall: dict[str, list[float]] = {name: [] for name in bodies[0]}
    categories: dict[str, list[str]] = {name: [] for name in bodies[0]}
    server: dict[str, list[dict]] = {name: [] for name in bodies[0]}
    hits = {"top1": 0, "top5": 0}
    headers = {"content-type": "application/json"}
    with httpx.Client(base_url=url, timeout=REQUEST_TIMEOUT_S, headers=headers) as client:
        for path, body in bodies[0].values():  # warm-up: lazy imports, first FPFH
            client.post(path, content=body).raise_for_status()
        for rep in range(repeats):
            for pair, requests in zip(pairs, bodies, strict=True):
                for name, (path, body) in requests.items():
                    start = time.perf_counter()
                    resp = client.post(path, content=body)
                    wall[name].append(1000 * (time.perf_counter() - start))
                    categories[name].append(pair.category)
                    resp.raise_for_status()
                    out = resp.json()
                    server[name].append(out["timing_ms"])
                    if rep == 0 and path == "/retrieve":
                        ids = [h["cad_id"] for h in out["results"]]
                        hits["top1"] += ids[:1] == [pair.cad_id]
                        hits["top5"] += pair.cad_id in ids
    latency = {name: _latency(wall[name], server[name], categories[name]) for name in wall}
    return latency, hits


def _latency(wall_ms: list[float], timings: list[dict], categories: Sequence[str]) -> dict:
    """Median and p90 of the wall times (and the median per category), the median HTTP
    overhead (wall time minus the server's total), and the median of each server-side
    timing_ms stage."""
    stages = STAGES
    overhead = [w - t["total"] for w, t in zip(wall_ms, timings, strict=True)]
    return {
        "median_ms": percentile_ms(wall_ms, 50),
        "overhead_median_ms": percentile_ms(overhead, 50),
        "median_ms_by_category": by_category(wall_ms, categories),
        "p90_ms": percentile_ms(wall_ms, 90),
        "server_median_ms": {
            s: percentile_ms([t[s] for t in timings if s in t], 50)
            for s in stages
            if any(s in t for t in timings)
        },
    }


@dataclass(frozen=True)
class Outcome:
    """One request of the load: its HTTP status (None: no answer) and client-side wall time."""

    status: int | None
    ms: float
    retry_after: bool = False  # the answer carried a Retry-After header


def run_clients(
    url: str, requests: Sequence[tuple[str, bytes]], clients: int, per_client: int
) -> tuple[list[Outcome], float]:
    """`clients` threads, each with its own connection, send `per_client` POSTs one after the
    other (client c's r-th is requests[(c + r) % len(requests)], as (path, JSON body)), all
    starting together. Nothing is retried: a 503 is an outcome. Returns the outcomes and the
    wall seconds from the common start to the last answer."""
    import httpx

    if clients < 1 or per_client < 1 or not requests:
        raise ValueError("run_clients needs at least one client, request and body")
    start_line = threading.Barrier(clients)
    headers = {"content-type": "application/json"}

    def client(c: int) -> tuple[float, float, list[Outcome]]:
        outcomes = []
        with httpx.Client(base_url=url, timeout=REQUEST_TIMEOUT_S, headers=headers) as http:
            try:
                http.get("/health")  # connect before the start, outside the timings
            except BaseException:
                start_line.abort()  # the others stop waiting (BrokenBarrierError)
                raise
            start_line.wait()
            began = time.perf_counter()
            for r in range(per_client):
                path, body = requests[(c + r) % len(requests)]
                sent = time.perf_counter()
                try:
                    resp = http.post(path, content=body)
                    status, retry = resp.status_code, "retry-after" in resp.headers
                except httpx.HTTPError:
                    status, retry = None, False
                outcomes.append(Outcome(status, 1000 * (time.perf_counter() - sent), retry))
            return began, time.perf_counter(), outcomes

    with ThreadPoolExecutor(max_workers=clients) as pool:
        runs = list(pool.map(client, range(clients)))
    wall_s = max(end for _, end, _ in runs) - min(began for began, _, _ in runs)
    return [o for _, _, outcomes in runs for o in outcomes], wall_s


def summarise_load(clients: int, outcomes: Sequence[Outcome], wall_s: float) -> dict:
    """Per load level: the latency of the answered (2xx) requests, their throughput over the
    wall time, the 503s (the service's admission limit; those with Retry-After counted apart)
    and every other failure (another status, or no answer)."""
    ok = [o.ms for o in outcomes if o.status is not None and 200 <= o.status < 300]
    refused = [o for o in outcomes if o.status == 503]
    lat = latency_summary(ok)
    return {
        "clients": clients,
        "requests": len(outcomes),
        "ok": len(ok),
        "status_503": len(refused),
        "status_503_retry_after": sum(o.retry_after for o in refused),
        "errors": len(outcomes) - len(ok) - len(refused),
        "p50_ms": lat["median_ms"],
        "p99_ms": lat["p99_ms"],
        "throughput_rps": round(len(ok) / wall_s, 2) if wall_s > 0 else float("nan"),
        "wall_s": round(wall_s, 2),
    }


def time_load(
    url: str, pairs: list[Pair], clients: Sequence[int], per_client: int
) -> dict[str, list[dict]]:
    """For each endpoint of LOAD_ENDPOINTS and each client count, one bounded load run: clients
    x per_client requests over the pairs' queries (the server is warm: time_http ran first)."""
    bodies = [_bodies(p) for p in pairs]
    out: dict[str, list[dict]] = {}
    for name in LOAD_ENDPOINTS:
        requests = [b[name] for b in bodies]
        out[name] = []
        for c in clients:
            outcomes, wall_s = run_clients(url, requests, c, per_client)
            out[name].append(summarise_load(c, outcomes, wall_s))
    return out


OVERHEAD_ENDPOINTS = ("POST /register (default top_k=3)", JSON_LISTS)  # base64, then lists


def compare_overhead(urls: Sequence[str], pairs: list[Pair], repeats: int) -> dict:
    """The HTTP overhead of the same requests to each server, in turn and in a random order
    per request: per endpoint, each server's median ms and the median ratio of each later
    server's overhead to the first's on the same request."""
    import httpx

    headers = {"content-type": "application/json"}
    clients = [httpx.Client(base_url=u, timeout=REQUEST_TIMEOUT_S, headers=headers) for u in urls]
    bodies = [{k: v for k, v in _bodies(p).items() if k in OVERHEAD_ENDPOINTS} for p in pairs]
    ms = {(i, name): [] for i in range(len(urls)) for name in OVERHEAD_ENDPOINTS}
    order = random.Random(0)
    try:
        for client in clients:  # warm-up
            for path, body in bodies[0].values():
                client.post(path, content=body).raise_for_status()
        for _ in range(repeats):
            for requests in bodies:
                for name, (path, body) in requests.items():
                    for i in order.sample(range(len(urls)), len(urls)):
                        start = time.perf_counter()
                        resp = clients[i].post(path, content=body)
                        wall = 1000 * (time.perf_counter() - start)
                        resp.raise_for_status()
                        ms[(i, name)].append(wall - resp.json()["timing_ms"]["total"])
    finally:
        for client in clients:
            client.close()
    out: dict = {}
    for name in OVERHEAD_ENDPOINTS:
        first = ms[(0, name)]
        out[name] = {
            url: {
                "overhead_median_ms": percentile_ms(ms[(i, name)], 50),
                "ratio_to_first": round(
                    statistics.median(b / a for a, b in zip(first, ms[(i, name)], strict=True)), 3
                ),
            }
            for i, url in enumerate(urls)
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=compare_overhead.__doc__)
    parser.add_argument("--urls", required=True, help="comma-separated base URLs of servers")
    parser.add_argument("--pairs", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=6)
    parser.add_argument("--points", type=int, default=5000)
    args = parser.parse_args()
    pairs = make_pairs(args.pairs, args.points)
    result = compare_overhead(args.urls.split(","), pairs, args.repeats)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
