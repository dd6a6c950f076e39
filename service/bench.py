"""A short benchmark for the README: HTTP latency of a real `corsair serve`, and our registration
engine against the Open3D FPFH + RANSAC baseline, side by side on the same query pairs.

    python -m service.bench --index .cache/demo-index --pairs 10 --repeats 3 --json bench.json

Queries come from the demo catalog's generated shapes (model `demo-<category>-<i:04d>` is
`model.shapes.generate(category, i)`), resampled and put under a random rigid pose. All times are
wall-clock milliseconds; rotation errors are degrees, up to the shape's symmetries.
"""

import argparse
import json
import logging
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.shapes import Shape, generate
from service.baselines.open3d_fpfh import register_open3d
from service.pipeline import Pipeline
from service.registration.geometry import random_rotation, rotation_error_up_to_symmetry
from service.settings import Settings

log = logging.getLogger("corsair.bench")
HEALTH_TIMEOUT_S = 120.0
REQUEST_TIMEOUT_S = 120.0
QUERY_SEED = 10_000  # the query is sample seed 10_000 + i, the catalog's CAD model is seed i
CAD_POINTS = 5_000  # points per model in the demo catalog (service.catalog.build_generated)
SUCCESS_DEG = 5.0
STAGES = ("encode", "retrieve", "match", "ransac", "refine")  # server timing_ms keys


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


def percentile_ms(values: list[float], q: float) -> float:
    """The q-th percentile (0-100) of values in ms, rounded to 0.1 ms."""
    return round(float(np.percentile(values, q)), 1) if values else float("nan")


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
            yield url
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _wait_healthy(httpx, url: str, proc: subprocess.Popen, server_log) -> None:
    """Poll GET /health until 200; raise (with the server's output) if it dies or times out."""
    deadline = time.monotonic() + HEALTH_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            server_log.seek(0)
            output = server_log.read().decode(errors="replace")[-2000:]
            raise RuntimeError(f"corsair serve exited with {proc.returncode}:\n{output}")
        try:
            if httpx.get(f"{url}/health", timeout=2.0).status_code == 200:
                return
        except httpx.TransportError:
            pass  # not listening yet
        time.sleep(0.25)
    raise TimeoutError(f"corsair serve was not healthy within {HEALTH_TIMEOUT_S:.0f} s")


def _bodies(pair: Pair) -> dict[str, tuple[str, bytes]]:
    """Each benchmarked request of one pair, as (path, JSON body), serialised once up front so
    that client-side encoding stays out of the timings."""
    base = {"category": pair.category, "points": pair.query.tolist()}
    return {
        "POST /retrieve (k=5)": ("/retrieve", json.dumps({**base, "k": 5}).encode()),
        "POST /register (top_k=1)": ("/register", json.dumps({**base, "top_k": 1}).encode()),
        "POST /register (default top_k=3)": ("/register", json.dumps(base).encode()),
        "POST /register (cad_id)": (
            "/register",
            json.dumps({**base, "cad_id": pair.cad_id}).encode(),
        ),
    }


def time_http(url: str, pairs: list[Pair], repeats: int) -> tuple[dict, dict]:
    """Sequential requests from one client. Returns (per-endpoint latency ms and server timing_ms
    medians, retrieval hits: top-1 and top-5 counts of the true model)."""
    import httpx

    bodies = [_bodies(p) for p in pairs]
    wall: dict[str, list[float]] = {name: [] for name in bodies[0]}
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
                    resp.raise_for_status()
                    out = resp.json()
                    server[name].append(out["timing_ms"])
                    if rep == 0 and path == "/retrieve":
                        ids = [h["cad_id"] for h in out["results"]]
                        hits["top1"] += ids[:1] == [pair.cad_id]
                        hits["top5"] += pair.cad_id in ids
    return {name: _latency(wall[name], server[name]) for name in wall}, hits


def _latency(wall_ms: list[float], timings: list[dict]) -> dict:
    """Median and p90 of the wall times, and the median of each server-side timing_ms stage."""
    stages = STAGES
    return {
        "median_ms": percentile_ms(wall_ms, 50),
        "p90_ms": percentile_ms(wall_ms, 90),
        "server_median_ms": {
            s: percentile_ms([t[s] for t in timings if s in t], 50)
            for s in stages
            if any(s in t for t in timings)
        },
    }


# ------------------------------------------------------------------------------------------------
# In process: our engine and the Open3D baseline on the same pairs
# ------------------------------------------------------------------------------------------------


def time_method(
    solve: Callable[[Pair], np.ndarray], pairs: list[Pair], repeats: int
) -> dict[str, float]:
    """Median wall ms of solve(pair) -> R (3, 3) over pairs x repeats, and the accuracy of the
    first repeat: fraction with RRE <= SUCCESS_DEG, median RRE in degrees."""
    solve(pairs[0])  # warm-up, not timed: first-call imports and allocations
    times, errors = [], []
    for rep in range(repeats):
        for pair in pairs:
            start = time.perf_counter()
            rot = solve(pair)
            times.append(1000 * (time.perf_counter() - start))
            if rep == 0:
                errors.append(rotation_error(pair, rot))
    return {
        "median_ms": percentile_ms(times, 50),
        "success_rate": round(float(np.mean(np.array(errors) <= SUCCESS_DEG)), 3),
        "median_rre_deg": round(float(np.median(errors)), 2),
    }


def compare_in_process(pipeline: Pipeline, pairs: list[Pair], repeats: int) -> dict[str, dict]:
    """Our pipeline (query encoding + symmetry-aided registration against the indexed model) and
    Open3D (FPFH of both clouds + RANSAC), each told which CAD model to register."""

    def ours(pair: Pair) -> np.ndarray:
        return pipeline.register(pair.query, pair.category, cad_id=pair.cad_id).best.result.rotation

    def open3d(pair: Pair) -> np.ndarray:
        return register_open3d(pair.query, pair.cad, seed=0)[0]

    return {
        "corsair": time_method(ours, pairs, repeats),
        "open3d": time_method(open3d, pairs, repeats),
    }


# ------------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------------


def machine() -> dict:
    return {
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
    }


def markdown(report: dict) -> str:
    """The report as a few Markdown lines and two tables."""
    m, c = report["machine"], report["config"]
    lines = [
        f"{c['pairs']} query pairs (chairs and tables), {c['points']} points each, "
        f"{c['repeats']} repeats; {m['cpu_count']} cores, {m['processor']}, Python {m['python']}",
        "",
        "| HTTP, sequential | median ms | p90 ms | "
        + " | ".join(f"server {k}" for k in STAGES)
        + " |",
        "|---|---:|---:|" + "---:|" * len(STAGES),
    ]
    for name, row in report["http"].items():
        s = row["server_median_ms"]
        cells = [row["median_ms"], row["p90_ms"]]
        cells += [s.get(k, "-") for k in STAGES]
        lines.append(f"| {name} | " + " | ".join(str(x) for x in cells) + " |")
    hits, n = report["retrieval"], c["pairs"]
    lines += [
        "",
        f"Retrieval of the source model: top-1 {hits['top1']}/{n}, top-5 {hits['top5']}/{n}.",
        "",
        f"| In process, CAD model given | median ms | RRE <= {SUCCESS_DEG:g} deg "
        "| median RRE deg |",
        "|---|---:|---:|---:|",
    ]
    names = {"corsair": "corsair (symmetry-aided)", "open3d": "Open3D FPFH + RANSAC 100k"}
    for key, row in report["in_process"].items():
        lines.append(
            f"| {names[key]} | {row['median_ms']} | {row['success_rate']:.0%} "
            f"| {row['median_rre_deg']} |"
        )
    lines += [
        "",
        f"Time ratio corsair / Open3D: {report['ratio_ours_over_open3d']:.2f}. Both times include "
        "the query's FPFH; Open3D's also the CAD model's (corsair reads it from the index), and "
        "Open3D's pose is RANSAC only, corsair's is ICP-polished.",
    ]
    return "\n".join(lines)


def run(index: Path, n_pairs: int, repeats: int, n_points: int) -> dict:
    """Every measurement of the benchmark, as a JSON-ready dict."""
    pairs = make_pairs(n_pairs, n_points)
    pipeline = Pipeline.from_settings(Settings(index_dir=index))
    check_catalog(pipeline, pairs)
    with served(index) as url:
        http, hits = time_http(url, pairs, repeats)
    in_process = compare_in_process(pipeline, pairs, repeats)
    ratio = in_process["corsair"]["median_ms"] / in_process["open3d"]["median_ms"]
    return {
        "machine": machine(),
        "config": {"pairs": n_pairs, "repeats": repeats, "points": n_points, "index": str(index)},
        "http": http,
        "retrieval": hits,
        "in_process": in_process,
        "ratio_ours_over_open3d": round(ratio, 3),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m service.bench", description=__doc__)
    parser.add_argument("--index", type=Path, required=True, help="index folder (the demo)")
    parser.add_argument("--pairs", type=int, default=10, help="query pairs, half chairs")
    parser.add_argument("--repeats", type=int, default=3, help="timed passes over the pairs")
    parser.add_argument("--points", type=int, default=5000, help="points per query")
    parser.add_argument("--json", type=Path, help="also write the numbers here")
    args = parser.parse_args(argv)
    if args.pairs < 1 or args.repeats < 1:
        parser.error("--pairs and --repeats must be at least 1")
    logging.basicConfig(level="INFO", format="%(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one INFO line per request otherwise
    log.info("benchmarking %d pairs x %d repeats on %s ...", args.pairs, args.repeats, args.index)
    report = run(args.index, args.pairs, args.repeats, args.points)
    print(markdown(report))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        log.info("wrote %s", args.json)


if __name__ == "__main__":
    main()
