"""The fault drills: the index rewritten under load (reload_drill), SIGKILL during uploads and a
restart on the killed folder (kill_drill), SIGTERM with requests in flight (term_drill).
tests/reliability/test_faults.py runs them smaller."""

from __future__ import annotations

import json
import random
import re
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

from bench.drill.server import Server, start_server
from bench.drill.traffic import (
    Outcome,
    client_for,
    cloud,
    register_body,
    retrieve_body,
    send,
    tally,
)
from index import store
from service.api.points import encode_points

FIRST_ACK_TIMEOUT_S = 60.0  # kill_drill: the longest wait for a round's first upload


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
