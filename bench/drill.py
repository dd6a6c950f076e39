"""Reliability drills against a real `corsair serve` on loopback: load, soak, reload, kill, term.

    .venv/bin/python bench/drill.py --requests 2000 --out docs/reliability.json \
        --doc docs/reliability.md          # (make drill)

Every drill returns a dict of figures: requests tried, accepted (2xx), rejected (503 with
Retry-After), failed (any other answer) and lost (no answer at all; for the kill drill: a model
acknowledged with 2xx that is missing after the restart). The script writes them as JSON and,
with --doc, as the table between the drill markers of docs/reliability.md. The tests in this
folder run the same drills, smaller, and assert on the same figures.

Only the loopback interface is used; each drill starts its own server on a free port, on its own
copy of a generated index (8 chairs, 8 tables), and stops it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import re
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np

from index import store
from model.shapes import generate
from service.api.points import encode_points

CORSAIR = Path(sys.executable).with_name("corsair")  # this venv's
START_TIMEOUT_S = 60.0
# The server's admission limits (the defaults, stated so the drills do not depend on them).
MAX_CONCURRENT, MAX_QUEUED = 2, 4
DOC_BEGIN, DOC_END = "<!-- drill:begin -->", "<!-- drill:end -->"
FIRST_ACK_TIMEOUT_S = 60.0  # kill_drill: the longest wait for a round's first upload


# -- the server --------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    proc: subprocess.Popen
    port: int
    log: Path

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def rss_kb(self) -> int:
        """Resident set size of the server process, from /proc (Linux)."""
        status = Path(f"/proc/{self.proc.pid}/status").read_text()
        return int(re.search(r"^VmRSS:\s+(\d+) kB", status, flags=re.M).group(1))

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")

    def tail(self, lines: int = 40) -> str:
        return "\n".join(self.log_text().splitlines()[-lines:])

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> int:
        """Send `sig` (if still running) and wait; SIGKILL after timeout_s. The return code."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def start_server(index_dir: Path, log: Path, **settings) -> Server:
    """`corsair serve` on a free loopback port; settings as CORSAIR_* variables, nested keys
    with "__" (limits__max_queued=4). Returns once /ready answers 200."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CORSAIR_")}
    env |= {"CORSAIR_RELOAD_INTERVAL_S": "0", "CORSAIR_LIMITS__MAX_CONCURRENT": str(MAX_CONCURRENT),
            "CORSAIR_LIMITS__MAX_QUEUED": str(MAX_QUEUED)}  # fmt: skip
    env["CORSAIR_FEATURES__MODELS"] = "{}"  # build_index's classical features for every category
    env |= {f"CORSAIR_{key.upper()}": str(value) for key, value in settings.items()}
    port = free_port()
    argv = [str(CORSAIR), "serve", "--index", str(index_dir), "--host", "127.0.0.1"]
    with open(log, "ab") as out:
        proc = subprocess.Popen(
            [*argv, "--port", str(port)], env=env, stdout=out, stderr=subprocess.STDOUT
        )
    server = Server(proc, port, log)
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"corsair serve exited with {proc.returncode}\n{server.tail()}")
        try:
            if httpx.get(server.url + "/ready", timeout=2).status_code == 200:
                return server
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            server.stop(signal.SIGKILL)
            raise RuntimeError(f"corsair serve not ready in {START_TIMEOUT_S} s\n{server.tail()}")
        time.sleep(0.05)


def build_index(out: Path, per_category: int = 8) -> Path:
    """The tests' small index (conftest.small_index): generated chairs and tables."""
    from model.demo import build_generated
    from service.features.classical import ClassicalExtractor

    extractor = ClassicalExtractor()
    for category, g in (("chair", 2), ("table", 4)):
        data = build_generated(category, per_category, extractor, g, seed=0, progress=False)
        store.write_category(out, data)
    return out


# -- requests and their figures ------------------------------------------------------------------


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


# -- drills ----------------------------------------------------------------------------------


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
    then runs itself likewise; x 1.5 for the client's and the scheduler's share of a busy
    machine. Behind an unbounded queue at twice the capacity, the latency would grow with the
    run's length and pass it within a few seconds."""
    return 1.5 * (MAX_QUEUED + 2 * MAX_CONCURRENT) * median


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


def reload_drill(server: Server, index_dir: Path, seconds: float = 4.0, threads: int = 3) -> dict:
    """Requests from `threads` threads (/register and /retrieve, in turn) while this process
    rewrites the chair category through index/store.py every 0.3 s, alternately with and
    without its last model, so the server's watcher (reload_interval_s) swaps its index under
    them. Every request must be answered 200, from either index."""
    full = store.read_category(index_dir, "chair")
    smaller = type(full)(full.category, full.symmetry_classes, full.extractor, full.models[:-1],
                         full.scale)  # fmt: skip
    known = {m.cad_id for m in full.models}
    stop, writes = threading.Event(), [0]
    outcomes: list[Outcome] = []
    lock = threading.Lock()
    bodies = [("/register", register_body(500)), ("/retrieve", retrieve_body(500))]

    def writer() -> None:
        while not stop.wait(0.3):
            store.write_category(index_dir, smaller if writes[0] % 2 == 0 else full)
            writes[0] += 1

    def hammer(k: int) -> None:
        i = k
        while not stop.is_set():
            path, body = bodies[i % 2]
            o = send(client, "POST", path, body)
            i += 1
            with lock:
                outcomes.append(o)

    before = server.log_text().count("index reloaded")
    with client_for(server, threads) as client, ThreadPoolExecutor(threads + 1) as pool:
        futures = [pool.submit(writer)] + [pool.submit(hammer, k) for k in range(threads)]
        time.sleep(seconds)
        stop.set()
        for f in futures:
            f.result()
    time.sleep(0.5)  # the last write's reload
    log = server.log_text()
    answered = {o.body.get("cad_id") for o in outcomes if o.accepted and o.body} - {None}
    answered |= {h["cad_id"] for o in outcomes if o.accepted and o.body
                 for h in o.body.get("results", [])}  # fmt: skip
    return {
        "drill": "reload",
        "duration_s": seconds,
        "index_writes": writes[0],
        "reloads": log.count("index reloaded") - before,
        "reload_retries": log.count("index reload from"),
        "unknown_cad_ids": sorted(answered - known),
        **tally(outcomes),
    }


def kill_drill(
    index_dir: Path,
    log: Path,
    rounds: int = 3,
    seed: int = 0,
    writers: int = 2,
    kill_after_s: tuple[float, float] = (0.8, 2.5),
) -> dict:
    """`rounds` times: start the server, check that every model acknowledged so far is served,
    upload new models from `writers` threads (POST /models), and SIGKILL the server at a random
    moment (seeded, `kill_after_s` after the round's first acknowledged upload) while uploads
    are in flight.
    A last start checks everything once more.

    lost_models: acknowledged (2xx) before a kill, missing after a restart. unanswered: uploads
    the kill cut off (no answer); committed_anyway: those of them present after the restart
    (written, but killed before the answer left). broken_restarts: starts on the killed folder
    that failed (the index on disk did not load). kills_mid_write: kills that left a category
    folder the manifest does not name (a write cut between its data and its commit)."""
    rng = random.Random(seed)
    shapes = [encode_points(cloud(1500, seed=s, shape=20 + s)) for s in range(4)]
    acknowledged: set[str] = set()
    unanswered: set[str] = set()
    missing: set[str] = set()
    outcomes: list[Outcome] = []
    lock = threading.Lock()
    broken_restarts, mid_write, present = 0, 0, set()

    for round_ in range(rounds + 1):
        mid_write += round_ > 0 and orphan_folders(index_dir) > 0
        try:
            store.CadIndex.load(index_dir)  # the folder itself: old or new, never broken
            server = start_server(index_dir, log)
        except Exception:  # noqa: BLE001 - the figure this drill reports
            broken_restarts += 1
            break
        listed = httpx.get(server.url + "/models?category=chair&limit=1000", timeout=30).json()
        present = {m["cad_id"] for m in listed["models"]}
        missing |= acknowledged - present
        if round_ == rounds:
            server.stop()
            break
        stop, first_ack = threading.Event(), threading.Event()

        def upload(w: int, server=server, round_=round_, stop=stop, first_ack=first_ack) -> None:
            with httpx.Client(base_url=server.url, timeout=60) as client:
                for k in range(10**6):
                    if stop.is_set():
                        return
                    cad_id = f"kill-{round_}-{w}-{k}"
                    body = {"cad_id": cad_id, "category": "chair", "points": shapes[k % 4]}
                    o = send(client, "POST", "/models", body)
                    with lock:
                        outcomes.append(o)
                        if o.accepted:
                            acknowledged.add(cad_id)
                            first_ack.set()
                        elif o.status is None:
                            unanswered.add(cad_id)
                    if o.status is None:
                        return

        with ThreadPoolExecutor(writers) as pool:
            futures = [pool.submit(upload, w) for w in range(writers)]
            # The random moment counts from the round's first acknowledged upload, so that a
            # slow start (a loaded machine, first-call imports) cannot leave nothing to lose.
            first_ack.wait(FIRST_ACK_TIMEOUT_S)
            time.sleep(rng.uniform(*kill_after_s))
            server.proc.send_signal(signal.SIGKILL)
            server.proc.wait(10)
            stop.set()
            for f in futures:
                f.result()
    figures = tally(outcomes)
    return {
        "drill": "kill",
        "kills": rounds,
        "acknowledged": len(acknowledged),
        "unanswered": len(unanswered),
        "committed_anyway": len(unanswered & present),
        "broken_restarts": broken_restarts,
        "kills_mid_write": mid_write,
        "lost_models": len(missing),
        "lost_model_ids": sorted(missing)[:10],
        **figures,
    }


def orphan_folders(index_dir: Path) -> int:
    """Category folders of index_dir that its manifest does not name."""
    manifest = json.loads((index_dir / store.MANIFEST).read_text())
    live = {entry["dir"] for entry in manifest["categories"].values()}
    return sum(p.is_dir() and p.name not in live for p in index_dir.iterdir())


def in_flight(server: Server) -> float:
    text = httpx.get(server.url + "/metrics", timeout=5).text
    return float(re.search(r"^corsair_http_requests_in_flight (\S+)", text, flags=re.M).group(1))


def term_drill(server: Server, slow: int = 3, body: dict | None = None) -> dict:
    """`slow` big /register requests in flight (MAX_CONCURRENT running, the rest queued), then
    SIGTERM: each must be answered 200, and the process must exit on its own afterwards."""
    body = body or register_body(20_000, top_k=5)
    with client_for(server, slow) as client, ThreadPoolExecutor(slow) as pool:
        futures = [pool.submit(send, client, "POST", "/register", body) for _ in range(slow)]
        deadline = time.monotonic() + 30
        while in_flight(server) < slow + 1:  # + this /metrics request
            if time.monotonic() > deadline or any(f.done() for f in futures):
                raise RuntimeError("the slow requests were not all in flight at once")
            time.sleep(0.01)
        sent = time.perf_counter()
        server.proc.send_signal(signal.SIGTERM)
        outcomes = [f.result() for f in futures]
    code = server.proc.wait(60)
    exit_s = time.perf_counter() - sent
    log = server.log_text()
    return {
        "drill": "term",
        "in_flight_at_sigterm": slow,
        "exit_code": code,
        "exit_after_s": round(exit_s, 2),
        "slowest_answer_s": round(max(o.seconds for o in outcomes), 2),
        "graceful_shutdown_logged": "Application shutdown complete" in log,
        **tally(outcomes),
    }


# -- the command -------------------------------------------------------------------------------


def _fresh(base: Path, name: str, index: Path) -> Path:
    return Path(shutil.copytree(index, base / name / "index"))


def run_all(requests: int, load_seconds: float, kills: int, work: Path) -> dict:
    index = build_index(work / "built")
    drills: list[tuple[str, Callable[[], dict]]] = []

    def with_server(name: str, drill: Callable[[Server, Path], dict], **settings) -> dict:
        index_dir = _fresh(work, name, index)
        server = start_server(index_dir, work / f"{name}.log", **settings)
        try:
            return drill(server, index_dir)
        finally:
            server.stop()

    drills = [
        ("load", lambda: with_server("load", lambda s, _: load_drill(s, seconds=load_seconds))),
        ("soak", lambda: with_server("soak", lambda s, _: soak_drill(s, requests=requests))),
        ("reload", lambda: with_server("reload", lambda s, d: reload_drill(s, d),
                                       reload_interval_s=0.2)),
        ("kill", lambda: kill_drill(_fresh(work, "kill", index), work / "kill.log", rounds=kills)),
        ("term", lambda: with_server("term", lambda s, _: term_drill(s))),
    ]  # fmt: skip
    results = {}
    for name, drill in drills:
        print(f"drill {name} ...", file=sys.stderr, flush=True)
        results[name] = drill()
        print(json.dumps(results[name]), file=sys.stderr, flush=True)
    return results


def table(results: dict) -> str:
    """The figures as a Markdown table, one row per drill."""
    rows = [
        "| drill | what | tried | accepted | rejected (503) | failed | lost | other figures |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    what = {
        "load": "POST /register at 2x capacity",
        "soak": "POST /retrieve, closed loop",
        "reload": "/register + /retrieve while the index is rewritten",
        "kill": "POST /models, SIGKILL mid-upload, restart",
        "term": "big /register in flight at SIGTERM",
    }
    for name, r in results["drills"].items():
        lost = r["lost_models"] if name == "kill" else r["lost"]
        extra = {
            "load": lambda r: (f"single {r['single_request_median_s']} s, capacity "
                               f"{r['capacity_rps']}/s, offered {r['offered_rps']}/s, served "
                               f"{r['served_rps']}/s; p50 {r.get('p50_s')} s, p99 "
                               f"{r.get('p99_s')} s (bound {r['p99_bound_s']} s)"),
            "soak": lambda r: (f"RSS {r['rss_after_warmup_kb'] // 1024} MiB after warm-up, "
                               f"{r['rss_end_kb'] // 1024} MiB at the end "
                               f"({r['rss_growth_pct']:+.1f} %); p99 {r.get('p99_s')} s"),
            "reload": lambda r: (f"{r['index_writes']} index writes, {r['reloads']} reloads "
                                 f"({r['reload_retries']} retried); p99 {r.get('p99_s')} s"),
            "kill": lambda r: (f"{r['kills']} kills; {r['acknowledged']} acknowledged, "
                               f"{r['unanswered']} cut off by a kill (of which "
                               f"{r['committed_anyway']} committed anyway); "
                               f"{r['kills_mid_write']} kills mid-write; broken restarts "
                               f"{r['broken_restarts']}"),
            "term": lambda r: (f"exit code {r['exit_code']} after {r['exit_after_s']} s; "
                               f"graceful shutdown logged: {r['graceful_shutdown_logged']}"),
        }[name](r)  # fmt: skip
        rows.append(
            f"| {name} | {what[name]} | {r['tried']} | {r['accepted']} | {r['rejected']} | "
            f"{r['failed']} | {lost} | {extra} |"
        )
    return "\n".join(rows)


def write_doc(doc: Path, results: dict, command: str) -> None:
    text = doc.read_text()
    if DOC_BEGIN not in text or DOC_END not in text:
        raise SystemExit(f"{doc} has no {DOC_BEGIN} ... {DOC_END} block to fill")
    m = results["machine"]
    block = (
        f"{DOC_BEGIN}\n`{command}`, {results['date']}, on {m['cpus']} CPUs ({m['platform']}, "
        f"Python {m['python']}):\n\n{table(results)}\n{DOC_END}"
    )
    head, rest = text.split(DOC_BEGIN, 1)
    doc.write_text(head + block + rest.split(DOC_END, 1)[1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=2000, help="soak drill: /retrieve count")
    parser.add_argument("--load-seconds", type=float, default=10.0, help="load drill duration")
    parser.add_argument("--kills", type=int, default=5, help="kill drill: SIGKILLs")
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    parser.add_argument("--doc", type=Path, help="fill the drill block of this Markdown file")
    args = parser.parse_args(argv)
    command = "bench/drill.py " + " ".join(argv if argv is not None else sys.argv[1:])
    with tempfile.TemporaryDirectory(prefix="corsair-drill-") as tmp:
        drills = run_all(args.requests, args.load_seconds, args.kills, Path(tmp))
    results = {
        "command": command,
        "date": time.strftime("%Y-%m-%d"),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
        },  # fmt: skip
        "drills": drills,
    }
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2) + "\n")
    if args.doc:
        write_doc(args.doc, results, command)
    print(table(results))
    bad = [n for n, r in drills.items()
           if r["server_errors"] or r["failed"] or (r["lost"] if n != "kill" else r["lost_models"])
           or r.get("broken_restarts")]  # fmt: skip
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
