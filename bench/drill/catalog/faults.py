"""catalog_kill (SIGKILL a replica mid-upload) and catalog_db_restart (stop PostgreSQL under
uploads and registrations, start it again)."""

from __future__ import annotations

import itertools
import random
import signal
import statistics
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import httpx

from bench.drill.catalog.common import (
    CATCH_UP_S,
    PROBE_S,
    RECOVERY_BOUND_S,
    RETRY_PAUSE_S,
    Ack,
    Catalog,
    common_problems,
    figures,
    http_client,
    missing_acks,
    model_body,
    serving,
    stored,
    until_consistent,
    upload,
)
from bench.drill.server import Server
from bench.drill.traffic import Outcome, register_body, send


@dataclass
class _Uploads:
    """What a drill's upload threads saw, shared between them under `lock`."""

    outcomes: list[Outcome] = field(default_factory=list)
    acks: list[Ack] = field(default_factory=list)
    cut_off: list[str] = field(default_factory=list)  # no answer from the killed replica
    lock: threading.Lock = field(default_factory=threading.Lock)


def kill_drill(catalog: Catalog, rounds: int = 3, seed: int = 0, threads: int = 2,
               kill_after_s: tuple[float, float] = (0.5, 1.5),
               servers: list[Server] | None = None) -> dict:  # fmt: skip
    """`rounds` times, killing each replica in turn: `threads` threads per replica upload back
    to back; at a random moment (seeded, after the victim's first ack of the round) the victim
    gets SIGKILL and is started again while the other keeps taking uploads. Then every
    acknowledged model must be in the database and served by both replicas. No answer from the
    victim is expected (cut_off); from the survivor it is a failure."""
    rng = random.Random(seed)
    seen = _Uploads()
    restarts, before_kill = [], 0
    with serving(catalog, "kill", servers) as servers:
        for round_ in range(rounds):
            victim = round_ % 2
            stop, first_ack = threading.Event(), threading.Event()
            with ThreadPoolExecutor(2 * threads) as pool:
                futures = [pool.submit(_upload_until, seen, servers[r].url, r, r == victim,
                                       f"kill-{round_}-{r}-{t}", stop, first_ack)
                           for r in (0, 1) for t in range(threads)]  # fmt: skip
                try:
                    first_ack.wait(60)
                    time.sleep(rng.uniform(*kill_after_s))
                    servers[victim].proc.send_signal(signal.SIGKILL)
                    killed_at = time.monotonic()
                    servers[victim].proc.wait(10)
                    servers[victim] = catalog.replica(f"kill-{victim}")
                    restarts.append(time.monotonic() - killed_at)
                    time.sleep(0.5)  # uploads to the survivor go on past the restart
                finally:
                    stop.set()
                for f in futures:
                    f.result()
            before_kill += sum(a.at < killed_at for a in seen.acks if a.cad_id.startswith(
                f"kill-{round_}-"))  # fmt: skip
        consistent = until_consistent(servers, catalog.url, ["chair"])
        lost = missing_acks(seen.acks, servers, catalog.url)
    db = stored(catalog.url)
    r = {
        "drill": "catalog_kill",
        "kills": rounds,
        "acknowledged": len(seen.acks),
        "acknowledged_before_kill": before_kill,
        "cut_off": len(seen.cut_off),
        "committed_anyway": sum(("chair", i) in db for i in seen.cut_off),
        "restart_s": round(statistics.median(restarts), 2),
        "consistent_after_s": consistent,
        **figures(seen.outcomes, lost),
    }
    r["unanswered_survivor"] = r["unanswered"] - r["cut_off"]
    r["problems"] = common_problems(r) + (
        [f"{r['unanswered_survivor']} uploads to the surviving replica without an answer"]
        if r["unanswered_survivor"] else [])  # fmt: skip
    if not before_kill:
        r["problems"].append("no upload was acknowledged before a kill")
    return r


def _upload_until(seen: _Uploads, url: str, replica: int, victim: bool, prefix: str,
                  stop: threading.Event, first_ack: threading.Event) -> None:  # fmt: skip
    """Uploads back to back until `stop`; the victim's thread ends at its first unanswered
    upload (the kill)."""
    with http_client(url) as client:
        for k in itertools.count():
            if stop.is_set():
                return
            cad_id = f"{prefix}-{k}"
            tries, ack = upload(client, model_body(cad_id, seed=k), replica)
            o = tries[-1]
            with seen.lock:
                seen.outcomes.append(o)
                if ack is not None:
                    seen.acks.append(ack)
                if o.status is None and victim:
                    seen.cut_off.append(cad_id)
            if ack is not None and victim:
                first_ack.set()
            if o.status is None and victim:
                return
            if o.rejected:
                time.sleep(float(o.retry_after))


# -- catalog_db_restart ------------------------------------------------------------------------


class _Probe:
    """/ready and /health of every replica, every PROBE_S, counted per phase of the outage."""

    def __init__(self, servers: list[Server], phase: list[str]):
        self.servers, self.phase = servers, phase
        self.counts: dict[str, dict[str, dict[str, int]]] = {}
        self.samples: dict[str, str] = {}  # "phase /path status" -> its first body
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> _Probe:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        with httpx.Client(timeout=10) as client:
            while not self._stop.wait(PROBE_S):
                for server, path in itertools.product(self.servers, ("/ready", "/health")):
                    phase = self.phase[0]
                    try:
                        r = client.get(server.url + path)
                        status, text = str(r.status_code), r.text
                    except httpx.HTTPError as exc:
                        status, text = "no answer", type(exc).__name__
                    per = self.counts.setdefault(phase, {}).setdefault(path, {})
                    per[status] = per.get(status, 0) + 1
                    self.samples.setdefault(f"{phase} {path} {status}", text[:200])


def db_restart_drill(catalog: Catalog, modes: tuple[str, ...] = ("fast", "immediate"),
                     down_s: float = 5.0, warm_s: float = 1.5,
                     servers: list[Server] | None = None) -> dict:  # fmt: skip
    """For each stop mode: both replicas get uploads and registrations back to back (one
    thread each); after warm_s PostgreSQL is stopped (pg_ctl -m mode) for down_s and started
    again. Every answer must be a 2xx or a 503 with Retry-After; then, without restarting the
    replicas, an upload must succeed on each again (recovery_s, from the start) and both must
    serve what the database holds (consistent_after_s). /ready and /health are reported as
    they answered, per phase.

    down_s is longer than the service's wait for a pooled connection (3 s, WAIT_S of
    index/postgres/catalog.py): with less, a request only waits the outage out."""
    outcomes: list[Outcome] = []
    acks: list[Ack] = []
    per_mode = {}
    with serving(catalog, "dbrestart", servers) as servers:
        for mode in modes:
            m = _outage(catalog, servers, mode, down_s, warm_s)
            outcomes += m.pop("outcomes")
            acks += m.pop("acks")
            per_mode[mode] = m
        lost = missing_acks(acks, servers, catalog.url)
    r = {"drill": "catalog_db_restart", "modes": per_mode, "acknowledged": len(acks),
         **figures(outcomes, lost)}  # fmt: skip
    r["problems"] = common_problems(r)
    if r["unanswered"]:
        r["problems"].append(f"{r['unanswered']} requests without an answer")
    for mode, m in per_mode.items():
        if None in m["recovery_s"]:
            r["problems"].append(f"{mode}: no 2xx upload within {RECOVERY_BOUND_S} s on a replica")
        if m["consistent_after_s"] is None:
            r["problems"].append(f"{mode}: the replicas did not catch up in {CATCH_UP_S} s")
    return r


def _outage(catalog: Catalog, servers: list[Server], mode: str, down_s: float,
            warm_s: float) -> dict:  # fmt: skip
    phase = ["before"]
    sent: list[tuple[int, str, str, float, Outcome]] = []  # replica, kind, phase, done, outcome
    acks: list[Ack] = []
    stop, lock = threading.Event(), threading.Lock()
    query = register_body(2000)

    def client(replica: int, kind: str) -> None:
        with http_client(servers[replica].url) as c:
            for k in itertools.count():
                if stop.is_set():
                    return
                at_send = phase[0]
                if kind == "upload":
                    tries, ack = upload(c, model_body(f"dbr-{mode}-{replica}-{k}", seed=k), replica)
                    o = tries[0]
                else:
                    o, ack = send(c, "POST", "/register", query), None
                with lock:
                    sent.append((replica, kind, at_send, time.monotonic(), o))
                    acks.extend([ack] if ack else [])
                if not o.accepted:
                    time.sleep(RETRY_PAUSE_S)

    with _Probe(servers, phase) as probe, ThreadPoolExecutor(4) as pool:
        futures = [pool.submit(client, r, kind) for r in (0, 1) for kind in ("upload", "register")]
        try:
            time.sleep(warm_s)
            phase[0], stopping = "down", time.monotonic()
            catalog.pg.stop(mode)
            stopped = time.monotonic()
            time.sleep(down_s)
            catalog.pg.start_again()
            up = time.monotonic()
            phase[0] = "after"
            recovery: list[float | None] = [None, None]
            while None in recovery and time.monotonic() - up < RECOVERY_BOUND_S:
                time.sleep(0.05)
                with lock:
                    for r in (0, 1):
                        done = [d for rep, kind, p, d, o in sent if rep == r and kind == "upload"
                                and p == "after" and o.accepted]  # fmt: skip
                        recovery[r] = round(min(done) - up, 3) if done else None
            time.sleep(1.0)  # more traffic after the recovery
        finally:
            stop.set()
        for f in futures:
            f.result()
    consistent = until_consistent(servers, catalog.url, ["chair"])
    statuses: dict[str, dict[str, dict[str, int]]] = {}
    for _, kind, p, _, o in sent:
        per = statuses.setdefault(p, {}).setdefault(kind, {})
        key = "no answer" if o.status is None else str(o.status)
        per[key] = per.get(key, 0) + 1
    return {
        "stop_s": round(stopped - stopping, 2),
        "outage_s": round(up - stopping, 2),
        "recovery_s": recovery,
        "consistent_after_s": consistent,
        "statuses": statuses,
        "probes": probe.counts,
        "probe_samples": probe.samples,
        "outcomes": [o for *_, o in sent],
        "acks": acks,
    }


# -- catalog_create_race -----------------------------------------------------------------------
