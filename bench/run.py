"""A short benchmark for the README: HTTP latency of a real `corsair serve` (sequential, and
under a bounded load of concurrent clients), our registration engine against the Open3D FPFH +
RANSAC baseline on the same query pairs, the encoder time per object at several query sizes, and
the resident memory of the service per 1,000 indexed CAD models.

    python -m bench.run --index .cache/demo-index --pairs 10 --repeats 3 --json bench.json

Queries come from the demo catalog's generated shapes (model `demo-<category>-<i:04d>` is
`model.shapes.generate(category, i)`), resampled and put under a random rigid pose. All times are
wall-clock milliseconds; rotation errors are degrees, up to the shape's symmetries. Memory is the
RSS of a fresh `corsair serve` subprocess after /ready, on indexes of synthetic copies of the
catalog's own models (same array sizes), at several catalog sizes; reported as the slope.
"""

import argparse
import json
import logging
import os
import platform
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tracemalloc
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.baselines.open3d_fpfh import register_open3d
from index import store
from model.shapes import Shape, generate
from service.api.points import encode_points
from service.geometry.rigid import random_rotation, rotation_error_up_to_symmetry
from service.malloc import keep_freed_memory
from service.pipeline import Pipeline
from service.settings import Settings

log = logging.getLogger("corsair.bench")
HEALTH_TIMEOUT_S = 120.0
REQUEST_TIMEOUT_S = 120.0
QUERY_SEED = 10_000  # the query is sample seed 10_000 + i, the catalog's CAD model is seed i
CAD_POINTS = 5_000  # points per model in the demo catalog (model.demo.CAD_POINTS)
SUCCESS_DEG = 5.0
STAGES = ("encode", "retrieve", "rerank", "match", "ransac", "verify", "refine")  # timing_ms keys
ENCODE_SIZES = (2_000, 5_000, 20_000)  # query points, encoder time per object
ENCODE_SHAPES = 5  # encoder queries cycle over generate(category, 0..4)
LOAD_CLIENTS = (1, 2, 4)  # concurrent clients of the bounded load
LOAD_REQUESTS = 8  # requests per client and endpoint
LOAD_ENDPOINTS = ("POST /retrieve (k=5)", "POST /register (default top_k=3)")  # of _bodies
JSON_LISTS = "POST /register (default top_k=3), points as JSON lists"
MEMORY_MODELS = (0, 1_000, 2_000)  # catalog sizes of the memory measurement
MEMORY_METHOD = (
    "RSS of a fresh `corsair serve` subprocess after /ready answers 200 (VmRSS and VmHWM of "
    "/proc/<pid>/status), no request served, index of synthetic copies of the catalog's models"
)


@dataclass(frozen=True)
class Pair:
    """A query cloud and the catalog model it was sampled from: ``query ≈ rot @ cad + trans``."""

    category: str
    cad_id: str
    shape: Shape
    query: np.ndarray  # xyz (N, 3) float32
    cad: np.ndarray  # xyz (CAD_POINTS, 3) float32, the points the catalog indexed
    rot: np.ndarray  # (3, 3)
    trans: np.ndarray  # (3,), query units


def make_pairs(n_pairs: int, n_points: int) -> list[Pair]:
    """n_pairs queries, chairs and tables alternating, model i = generate(category, i)."""
    pairs = []
    for j in range(n_pairs):
        category, i = ("chair", "table")[j % 2], j // 2
        shape = generate(category, i)
        rng = np.random.default_rng([QUERY_SEED, j])
        rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, size=3)
        query = (shape.sample(n_points, seed=QUERY_SEED + i) @ rot.T + trans).astype(np.float32)
        cad = shape.sample(CAD_POINTS, seed=i)
        pairs.append(Pair(category, f"demo-{category}-{i:04d}", shape, query, cad, rot, trans))
    return pairs


def check_catalog(pipeline: Pipeline, pairs: list[Pair]) -> None:
    """Fail early, and say why, when the index is not a demo catalog big enough for the pairs."""
    for pair in pairs:
        if pair.cad_id not in pipeline.category(pair.category):
            raise ValueError(
                f"{pair.cad_id} is not in the index; benchmark a demo catalog "
                "(`corsair index demo`) with enough models for --pairs"
            )


def rotation_error(pair: Pair, rot_est: np.ndarray) -> float:
    """RRE in degrees up to the shape's rotations about up; for a continuous rotation symmetry
    only the up axis is determined, so then the angle between the estimated and true up axes."""
    if not np.all(np.isfinite(rot_est)):
        return float("inf")
    if pair.shape.symmetry.rotation_order == 0:
        up_est, up_true = rot_est[:, 1], pair.rot[:, 1]  # R @ e_y
        return float(np.degrees(np.arccos(np.clip(up_est @ up_true, -1.0, 1.0))))
    return rotation_error_up_to_symmetry(rot_est, pair.rot, pair.shape.rotations_about_up())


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


# ------------------------------------------------------------------------------------------------
# The server, over HTTP
# ------------------------------------------------------------------------------------------------


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def served(index: Path) -> Iterator[str]:
    """Run `corsair serve --index index` on a free local port until the block ends; yields its URL.

    The server is always killed on exit, also when start-up or the benchmark fails.
    """
    with serving(index) as (url, _pid):
        yield url


@contextmanager
def serving(index: Path) -> Iterator[tuple[str, int]]:
    """As served, and yields (URL, the server's process id) once GET /ready answers 200."""
    import httpx

    corsair = Path(sys.executable).parent / "corsair"
    port = free_port()
    cmd = [str(corsair), "serve", "--index", str(index), "--port", str(port)]
    with tempfile.TemporaryFile() as server_log:
        proc = subprocess.Popen(
            [*cmd, "--log-level", "warning"], stdout=server_log, stderr=subprocess.STDOUT
        )
        try:
            url = f"http://127.0.0.1:{port}"
            _wait_healthy(httpx, url, proc, server_log)
            yield url, proc.pid
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _wait_healthy(httpx, url: str, proc: subprocess.Popen, server_log) -> None:
    """Poll GET /ready until 200 (the index and the extractors are loaded); raise (with the
    server's output) if it dies or times out."""
    deadline = time.monotonic() + HEALTH_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            server_log.seek(0)
            output = server_log.read().decode(errors="replace")[-2000:]
            raise RuntimeError(f"corsair serve exited with {proc.returncode}:\n{output}")
        try:
            if httpx.get(f"{url}/ready", timeout=2.0).status_code == 200:
                return
        except httpx.TransportError:
            pass  # not listening yet
        time.sleep(0.25)
    raise TimeoutError(f"corsair serve was not healthy within {HEALTH_TIMEOUT_S:.0f} s")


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


def by_category(values: Sequence[float], categories: Sequence[str]) -> dict[str, float]:
    """The median of the values of each category. Chairs and tables take different times, so
    the median over both lands between the two groups and moves more than either."""
    return {
        c: percentile_ms([v for v, k in zip(values, categories, strict=True) if k == c], 50)
        for c in sorted(set(categories))
    }


def _latency(wall_ms: list[float], timings: list[dict], categories: Sequence[str]) -> dict:
    """Median and p90 of the wall times (and the median per category), and the median of each
    server-side timing_ms stage."""
    stages = STAGES
    return {
        "median_ms": percentile_ms(wall_ms, 50),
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


# ------------------------------------------------------------------------------------------------
# In process: our engine and the Open3D baseline on the same pairs
# ------------------------------------------------------------------------------------------------


def time_methods(
    solvers: dict[str, Callable[[Pair], np.ndarray]], pairs: list[Pair], repeats: int
) -> dict[str, dict]:
    """Per method, the median wall ms of solve(pair) -> R (3, 3) over pairs x repeats (overall
    and per category), and the accuracy of the first repeat: fraction with RRE <= SUCCESS_DEG,
    median RRE in degrees. The methods take turns on each pair (the first one alternating), so
    a machine whose speed drifts during the run slows them alike and their ratio holds."""
    names = list(solvers)
    for name in names:  # warm-up, not timed: first-call imports and allocations
        solvers[name](pairs[0])
    times: dict[str, list[float]] = {name: [] for name in names}
    errors: dict[str, list[float]] = {name: [] for name in names}
    categories = []
    for rep in range(repeats):
        for i, pair in enumerate(pairs):
            categories.append(pair.category)
            shift = (rep + i) % len(names)
            for name in names[shift:] + names[:shift]:
                start = time.perf_counter()
                rot = solvers[name](pair)
                times[name].append(1000 * (time.perf_counter() - start))
                if rep == 0:
                    errors[name].append(rotation_error(pair, rot))
    return {
        name: {
            "median_ms": percentile_ms(times[name], 50),
            "median_ms_by_category": by_category(times[name], categories),
            "success_rate": round(float(np.mean(np.array(errors[name]) <= SUCCESS_DEG)), 3),
            "median_rre_deg": round(float(np.median(errors[name])), 2),
        }
        for name in names
    }


def compare_in_process(pipeline: Pipeline, pairs: list[Pair], repeats: int) -> dict[str, dict]:
    """Our pipeline (query encoding + symmetry-aided registration against the indexed model) and
    Open3D (FPFH of both clouds + RANSAC), each told which CAD model to register, taking turns
    on each pair."""

    def ours(pair: Pair) -> np.ndarray:
        return pipeline.register(pair.query, pair.category, cad_id=pair.cad_id).best.result.rotation

    def open3d(pair: Pair) -> np.ndarray:
        return register_open3d(pair.query, pair.cad, seed=0)[0]

    return time_methods({"corsair": ours, "open3d": open3d}, pairs, repeats)


# ------------------------------------------------------------------------------------------------
# In process: encoder time per object, through the service's feature path
# ------------------------------------------------------------------------------------------------


def extractor_name(extractor) -> dict:
    """What identifies the extractor that serves a category (a subset of its describe())."""
    keys = ("name", "version", "voxel_size", "architecture", "global_feature", "trained")
    return {k: v for k, v in extractor.describe().items() if k in keys}


def encoder_queries(category: str, n_points: int, count: int) -> list[np.ndarray]:
    """count queries of n_points, generate(category, i % ENCODE_SHAPES) under random poses."""
    queries = []
    for j in range(count):
        rng = np.random.default_rng([QUERY_SEED, n_points, j])
        rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, size=3)
        shape = generate(category, j % ENCODE_SHAPES)
        queries.append(shape.sample(n_points, seed=QUERY_SEED + j) @ rot.T + trans)
    return [q.astype(np.float32) for q in queries]


def time_encoder(
    pipeline: Pipeline, categories: Sequence[str], sizes: Sequence[int], repeats: int
) -> dict[str, dict]:
    """Per category, the extractor serving it (Pipeline.extractor_for: its learned model when
    one is shipped, else the default) and, per query size, the median and p90 ms of
    pipeline.encode(points, category, scale): validation, scaling, voxelising, features. One
    untimed warm-up per category and size; `median_voxels`: points the features describe."""
    out = {}
    for category in categories:
        scale = pipeline.category(category).scale
        rows = []
        for n in sizes:
            queries = encoder_queries(category, n, repeats)
            pipeline.encode(queries[0], category, scale)  # warm-up: first-call allocations
            times, voxels = [], []
            for q in queries:
                start = time.perf_counter()
                feats = pipeline.encode(q, category, scale)
                times.append(1000 * (time.perf_counter() - start))
                voxels.append(len(feats.xyz))
            lat = latency_summary(times)
            rows.append(
                {
                    "points": n,
                    "n": lat["n"],
                    "median_ms": lat["median_ms"],
                    "p90_ms": lat["p90_ms"],
                    "median_voxels": int(np.median(voxels)),
                }
            )
        out[category] = {
            "extractor": extractor_name(pipeline.extractor_for(category)),
            "sizes": rows,
        }
    return out


# ------------------------------------------------------------------------------------------------
# Memory per 1k CAD models: a fresh server per catalog size
# ------------------------------------------------------------------------------------------------


def synthetic_index(template: Path, out: Path, n_models: int, seed: int = 0) -> int:
    """Write at `out` an index of n_models synthetic models, spread round-robin over the
    categories of the index at `template`: model j of a category is a copy of the template's
    model j % count with small perturbations (the same array shapes and dtypes, so the same
    bytes, but no shared memory), with the template's extractor, G and scale, so a server with
    the template's settings serves it. n_models 0: an index with no categories. Returns the
    bytes of the models' arrays (xyz + local + global)."""
    names = sorted(store.read_manifest(template)["categories"])
    if not names:
        raise ValueError(f"{template} has no categories to copy")
    out.mkdir(parents=True, exist_ok=True)
    if n_models == 0:
        manifest = {"format": store.FORMAT, "categories": {}}
        (out / store.MANIFEST).write_text(json.dumps(manifest, indent=2))
        return 0
    rng = np.random.default_rng(seed)
    nbytes = 0
    for c, name in enumerate(names):
        count = len(range(c, n_models, len(names)))
        if count == 0:
            continue
        data = store.read_category(template, name)
        models = []
        for j in range(count):
            src = data.models[j % len(data.models)]
            xyz = src.xyz + rng.normal(0.0, 1e-4, src.xyz.shape)
            local = src.local * (1.0 + rng.normal(0.0, 1e-3, src.local.shape))
            glob = src.global_ + rng.normal(0.0, 1e-4, src.global_.shape)
            model = store.CadModel(
                f"synthetic-{name}-{j:06d}", name, f"synthetic:{src.cad_id}",
                xyz.astype(np.float32), local.astype(np.float32), glob.astype(np.float32),
                src.symmetry_classes,
            )  # fmt: skip
            nbytes += model.xyz.nbytes + model.local.nbytes + model.global_.nbytes
            models.append(model)
        cat = store.CategoryData(
            name, data.symmetry_classes, data.extractor, tuple(models), data.scale
        )
        store.write_category(out, cat)
    return nbytes


def process_memory_kib(pid: int) -> dict[str, int]:
    """VmRSS (resident now) and VmHWM (peak resident) of a process, KiB, from /proc (Linux)."""
    status = Path(f"/proc/{pid}/status").read_text()
    found = dict(re.findall(r"^(VmRSS|VmHWM):\s+(\d+) kB", status, flags=re.M))
    return {"rss_kib": int(found["VmRSS"]), "hwm_kib": int(found["VmHWM"])}


def slope_per_1k(models: Sequence[float], values: Sequence[float]) -> float:
    """The least-squares slope of values against models, per 1,000 models (two sizes: the
    difference quotient). Needs at least two distinct sizes."""
    if len(models) != len(values) or len(set(models)) < 2:
        raise ValueError("the slope needs values at two or more distinct catalog sizes")
    x = np.asarray(models, dtype=np.float64) / 1000.0
    return float(np.polyfit(x, np.asarray(values, dtype=np.float64), 1)[0])


def measure_memory(template: Path, sizes: Sequence[int]) -> dict:
    """For each catalog size, a synthetic index (synthetic_index) served by a fresh `corsair
    serve`, its memory read once /ready answers; and the MiB per 1,000 models, as slopes of
    resident (VmRSS), peak resident (VmHWM) and of the models' arrays alone."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="corsair-bench-memory-") as tmp:
        for n in sizes:
            folder = Path(tmp) / f"n{n}"
            nbytes = synthetic_index(template, folder, n)
            with serving(folder) as (_url, pid):
                mem = process_memory_kib(pid)
            shutil.rmtree(folder)
            row = {"models": n, "rss_mib": mem["rss_kib"] / 1024, "hwm_mib": mem["hwm_kib"] / 1024}
            rows.append({**row, "arrays_mib": nbytes / 2**20})
    ns = [r["models"] for r in rows]

    def per_1k(key: str) -> float:
        return round(slope_per_1k(ns, [r[key] for r in rows]), 1)

    return {
        "method": MEMORY_METHOD,
        "template": str(template),
        "rows": [{k: v if k == "models" else round(v, 1) for k, v in r.items()} for r in rows],
        "rss_mib_per_1k_models": per_1k("rss_mib"),
        "hwm_mib_per_1k_models": per_1k("hwm_mib"),
        "arrays_mib_per_1k_models": per_1k("arrays_mib"),
    }


def measure_prepared(pipeline: Pipeline) -> dict:
    """What registering against a model derives from it and keeps (its symmetry split, KD-tree,
    distance field and ICP grid: `engine.prepare`), for every model of the pipeline's index: the
    Python-traced allocations per model (tracemalloc, which sees numpy's and scipy's buffers),
    and the distance fields' own bytes. The serving process holds this on top of the memory
    table, once each model has been registered against (it is built lazily)."""
    cads = list(pipeline.indexed_models())
    if not cads:
        return {"models": 0}
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for cad, g in cads:
            pipeline.engine.prepare(cad, g)
        traced = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    fields = [pipeline.engine.distance_field(cad).nbytes for cad, _ in cads]
    return {
        "models": len(cads),
        "traced_kib_per_model": round(traced / len(cads) / 1024, 1),
        "field_kib_median": round(float(np.median(fields)) / 1024, 1),
        "mib_per_1k_models": round(traced / len(cads) * 1000 / 2**20, 1),
    }


# ------------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------------


def machine() -> dict:
    return {
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "load_average_1m": round(os.getloadavg()[0], 2),  # at the start: was the machine quiet?
    }


def markdown(report: dict) -> str:
    """The report as a few Markdown lines and a table per measurement."""
    m, c = report["machine"], report["config"]
    lines = [
        f"{c['pairs']} query pairs (chairs and tables), {c['points']} points each, "
        f"{c['repeats']} repeats; {m['cpu_count']} cores, {m['processor']}, Python {m['python']}, "
        f"load average {m.get('load_average_1m', '-')} at the start",
        "",
        "| HTTP, sequential | median ms | chair / table ms | p90 ms | "
        + " | ".join(f"server {k}" for k in STAGES)
        + " |",
        "|---|---:|---:|---:|" + "---:|" * len(STAGES),
    ]
    for name, row in report["http"].items():
        s = row["server_median_ms"]
        cells = [row["median_ms"], _per_category(row), row["p90_ms"]]
        cells += [s.get(k, "-") for k in STAGES]
        lines.append(f"| {name} | " + " | ".join(str(x) for x in cells) + " |")
    hits, n = report["retrieval"], c["pairs"]
    lines += [
        "",
        "Points travel as the Python client sends an array: base64 float32, 80 KB for 5,000 "
        "points. The last row sends the same request as nested JSON lists (330 KB), as a "
        "client without ours would.",
        "",
        f"Retrieval of the source model: top-1 {hits['top1']}/{n}, top-5 {hits['top5']}/{n}.",
        "",
        "| In process, CAD model given | median ms | chair / table ms "
        f"| RRE <= {SUCCESS_DEG:g} deg | median RRE deg |",
        "|---|---:|---:|---:|---:|",
    ]
    names = {"corsair": "corsair (symmetry-aided)", "open3d": "Open3D FPFH + RANSAC 100k"}
    for key, row in report["in_process"].items():
        lines.append(
            f"| {names[key]} | {row['median_ms']} | {_per_category(row)} "
            f"| {row['success_rate']:.0%} | {row['median_rre_deg']} |"
        )
    lines += [
        "",
        f"Time ratio corsair / Open3D: {report['ratio_ours_over_open3d']:.2f} (the two take "
        "turns on each pair). Both times include "
        "the query's features (corsair: its category's extractor; Open3D: FPFH); Open3D's also "
        "the CAD model's (corsair reads them from the index), and Open3D's pose is RANSAC only, "
        "corsair's is ICP-polished.",
    ]
    lines += ["", *markdown_load(report), "", *markdown_encoder(report), ""]
    lines += markdown_memory(report)
    return "\n".join(lines)


def _per_category(row: dict) -> str:
    """'98.1 / 170.2' from median_ms_by_category (chairs first); '-' in reports without it."""
    by = row.get("median_ms_by_category")
    return " / ".join(str(by[c]) for c in sorted(by)) if by else "-"


def markdown_load(report: dict) -> list[str]:
    c, limits = report["config"], report["config"]["limits"]
    lines = [
        f"Bounded load: C concurrent clients, {c['load_requests_per_client']} requests each per "
        f"endpoint, no retries; the service runs {limits['max_concurrent']} heavy requests at "
        f"once and queues {limits['max_queued']} (more get 503 with Retry-After). Latency of the "
        "answered requests; throughput = answered / wall time.",
        "",
        "| HTTP, concurrent | clients | p50 ms | p99 ms | req/s | 503 | other errors |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, rows in report["load"].items():
        for r in rows:
            cells = [r["clients"], r["p50_ms"], r["p99_ms"], r["throughput_rps"]]
            cells += [f"{r['status_503']}/{r['requests']}", r["errors"]]
            lines.append(f"| {name} | " + " | ".join(str(x) for x in cells) + " |")
    return lines


def markdown_encoder(report: dict) -> list[str]:
    c = report["config"]
    lines = [
        f"Encoder time per object, in process (`Pipeline.encode`: validation, scaling, voxelising, "
        f"features), {c['encode_repeats']} queries per size:",
        "",
        "| category | extractor | points | median ms | p90 ms | voxels (median) |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for category, entry in report["encoder"].items():
        e = entry["extractor"]
        name = " ".join(str(e[k]) for k in ("name", "version") if k in e)
        for r in entry["sizes"]:
            cells = [category, name, f"{r['points']:,}", r["median_ms"], r["p90_ms"]]
            lines.append("| " + " | ".join(str(x) for x in [*cells, r["median_voxels"]]) + " |")
    return lines


def markdown_memory(report: dict) -> list[str]:
    m = report["memory"]
    lines = [
        f"Memory per 1,000 CAD models: {m['method']}.",
        "",
        "| models | RSS MiB | peak RSS MiB | models' arrays MiB |",
        "|---:|---:|---:|---:|",
    ]
    for r in m["rows"]:
        lines.append(f"| {r['models']:,} | {r['rss_mib']} | {r['hwm_mib']} | {r['arrays_mib']} |")
    lines += [
        "",
        f"Per 1,000 models: {m['rss_mib_per_1k_models']} MiB resident, "
        f"{m['hwm_mib_per_1k_models']} MiB peak, of which the models' arrays "
        f"{m['arrays_mib_per_1k_models']} MiB (the slope over the catalog sizes).",
    ]
    p = report.get("prepared", {})
    if p.get("models"):
        lines += [
            "",
            f"Once registered against, each model also keeps its symmetry split, KD-tree, "
            f"distance field and ICP grid: {p['traced_kib_per_model']} KiB per model traced over "
            f"the {p['models']} models of the index (distance field alone: median "
            f"{p['field_kib_median']} KiB), {p['mib_per_1k_models']} MiB per 1,000 models.",
        ]
    return lines


@dataclass(frozen=True)
class Options:
    """The sizes of the measurements beyond the pairs (main's defaults are the module's)."""

    encode_sizes: tuple[int, ...] = ENCODE_SIZES
    encode_repeats: int = 10
    load_clients: tuple[int, ...] = LOAD_CLIENTS
    load_requests: int = LOAD_REQUESTS
    memory_models: tuple[int, ...] = MEMORY_MODELS


def run(
    index: Path, n_pairs: int, repeats: int, n_points: int, options: Options | None = None
) -> dict:
    """Every measurement of the benchmark, as a JSON-ready dict. One after the other, never
    overlapping: HTTP (sequential, then under load), in process, encoder, memory."""
    opts = options or Options()
    the_machine = machine()
    pairs = make_pairs(n_pairs, n_points)
    settings = Settings(index_dir=index)
    pipeline = Pipeline.from_settings(settings)
    check_catalog(pipeline, pairs)
    with served(index) as url:
        http, hits = time_http(url, pairs, repeats)
        load = time_load(url, pairs, opts.load_clients, opts.load_requests)
    in_process = compare_in_process(pipeline, pairs, repeats)
    ratio = in_process["corsair"]["median_ms"] / in_process["open3d"]["median_ms"]
    categories = sorted(dict.fromkeys(p.category for p in pairs))
    encoder = time_encoder(pipeline, categories, opts.encode_sizes, opts.encode_repeats)
    memory = measure_memory(index, opts.memory_models)
    prepared = measure_prepared(pipeline)
    limits = settings.limits
    return {
        "machine": the_machine,
        "config": {
            "pairs": n_pairs,
            "repeats": repeats,
            "points": n_points,
            "index": str(index),
            "encode_sizes": list(opts.encode_sizes),
            "encode_repeats": opts.encode_repeats,
            "load_clients": list(opts.load_clients),
            "load_requests_per_client": opts.load_requests,
            "memory_models": list(opts.memory_models),
            "limits": {"max_concurrent": limits.max_concurrent, "max_queued": limits.max_queued},
        },
        "http": http,
        "retrieval": hits,
        "in_process": in_process,
        "ratio_ours_over_open3d": round(ratio, 3),
        "load": load,
        "encoder": encoder,
        "memory": memory,
        "prepared": prepared,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.run", description=__doc__)
    parser.add_argument("--index", type=Path, required=True, help="index folder (the demo)")
    parser.add_argument("--pairs", type=int, default=10, help="query pairs, half chairs")
    parser.add_argument("--repeats", type=int, default=3, help="timed passes over the pairs")
    parser.add_argument("--points", type=int, default=5000, help="points per query")
    parser.add_argument("--json", type=Path, help="also write the numbers here")
    parser.add_argument(
        "--encode-sizes",
        type=int,
        nargs="+",
        default=list(ENCODE_SIZES),
        metavar="N",
        help="query sizes (points) of the encoder timing",
    )
    parser.add_argument(
        "--encode-repeats", type=int, default=10, help="timed encodings per category and size"
    )
    parser.add_argument(
        "--load-clients",
        type=int,
        nargs="+",
        default=list(LOAD_CLIENTS),
        metavar="C",
        help="concurrent clients of each bounded-load run",
    )
    parser.add_argument(
        "--load-requests",
        type=int,
        default=LOAD_REQUESTS,
        help="requests per client, endpoint and load run",
    )
    parser.add_argument(
        "--memory-models",
        type=int,
        nargs="+",
        default=list(MEMORY_MODELS),
        metavar="N",
        help="catalog sizes of the memory slope (two or more)",
    )
    args = parser.parse_args(argv)
    if args.pairs < 1 or args.repeats < 1:
        parser.error("--pairs and --repeats must be at least 1")
    if args.encode_repeats < 1 or args.load_requests < 1:
        parser.error("--encode-repeats and --load-requests must be at least 1")
    if min(args.encode_sizes) < 1 or min(args.load_clients) < 1:
        parser.error("--encode-sizes and --load-clients must be at least 1")
    if min(args.memory_models) < 0 or len(set(args.memory_models)) < 2:
        parser.error("--memory-models needs two or more distinct sizes, none negative")
    options = Options(
        tuple(args.encode_sizes), args.encode_repeats, tuple(args.load_clients),
        args.load_requests, tuple(args.memory_models),
    )  # fmt: skip
    logging.basicConfig(level="INFO", format="%(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one INFO line per request otherwise
    log.info("benchmarking %d pairs x %d repeats on %s ...", args.pairs, args.repeats, args.index)
    keep_freed_memory()  # the in-process timings, as the service runs (service/malloc.py)
    report = run(args.index, args.pairs, args.repeats, args.points, options)
    print(markdown(report))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        log.info("wrote %s", args.json)


if __name__ == "__main__":
    main()
