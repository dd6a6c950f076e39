"""catalog_writers: writer processes upload at once to both replicas (or all to one); every
acknowledged model must be stored and served by both replicas within CONVERGENCE_BOUND_S."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict

import httpx

from bench.drill.catalog.common import (
    CONVERGENCE_BOUND_S,
    POLL_S,
    UPLOAD_DEADLINE_S,
    Ack,
    Catalog,
    common_problems,
    figures,
    http_client,
    listed,
    missing_acks,
    model_body,
    serving,
    until_consistent,
    upload,
)
from bench.drill.server import Server
from bench.drill.traffic import Outcome, quantile


class Watcher:
    """When each replica first served each version of each model of `category`: its listing
    polled back to back (POLL_S apart), a sighting timed at the listing's answer, so a delay is
    over-estimated by at most one listing's round trip (`poll_s`)."""

    def __init__(self, servers: list[Server], category: str):
        self.servers, self.category = servers, category
        self.seen: list[dict[str, list[tuple[int, float]]]] = [{} for _ in servers]
        self.rounds: list[float] = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._poll, args=(i,), daemon=True)
                         for i in range(len(servers))]  # fmt: skip

    def start(self) -> Watcher:
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join()

    def served_at(self, replica: int, ack: Ack) -> float | None:
        """When `replica` first listed the model at the ack's version or a newer one."""
        for version, at in list(self.seen[replica].get(ack.cad_id, ())):
            if version >= ack.version:
                return at
        return None

    def wait_for(self, acks: list[Ack], timeout_s: float) -> None:
        """Until both replicas served every ack, or timeout_s."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and any(
            self.served_at(r, a) is None for a in acks for r in range(len(self.servers))
        ):
            time.sleep(0.05)

    def _poll(self, replica: int) -> None:
        seen = self.seen[replica]
        with httpx.Client(base_url=self.servers[replica].url, timeout=30) as client:
            while not self._stop.is_set():
                sent = time.monotonic()
                try:
                    models = listed(client, self.category)
                except httpx.HTTPError:
                    continue
                at = time.monotonic()
                self.rounds.append(at - sent)
                for cad_id, version in models.items():
                    history = seen.setdefault(cad_id, [])
                    if not history or history[-1][0] < version:
                        history.append((version, at))
                self._stop.wait(POLL_S)


def writer_jobs(w: int, uploads: int, shared: int, targets: int = 2) -> list[tuple[str, int, int]]:
    """Writer w's uploads as (cad_id, replica, seed), alternately to each of the first
    `targets` replicas: its own cad_ids, and every fifth one of `shared` cad_ids that every
    writer writes (replacements across writers and replicas)."""
    jobs = []
    for k in range(uploads):
        cad_id = f"shared-{k // 5 % shared}" if shared and k % 5 == 0 else f"w{w}-{k}"
        jobs.append((cad_id, (w + k) % targets, 1000 * w + k))
    return jobs


# A writer process: `python -c WRITER`, its jobs as one JSON line on stdin.
WRITER = "from bench.drill.catalog.writers import writer_main; writer_main()"


def writer_main() -> None:
    """One writer process (writers_drill starts them): reads {"urls", "jobs"} as a JSON line,
    prepares its bodies and says "ready"; at the line "go" sends every upload at once, one
    thread each, and prints its outcomes and acks as JSON."""
    spec = json.loads(sys.stdin.readline())
    jobs = [(model_body(cad_id, seed), replica) for cad_id, replica, seed in spec["jobs"]]
    clients = [http_client(url, len(jobs)) for url in spec["urls"]]
    print("ready", flush=True)
    sys.stdin.readline()
    with ThreadPoolExecutor(len(jobs)) as pool:
        done = list(pool.map(lambda j: upload(clients[j[1]], j[0], j[1], UPLOAD_DEADLINE_S),
                             jobs))  # fmt: skip
    print(json.dumps({"outcomes": [asdict(o) for tries, _ in done for o in tries],
                      "acks": [asdict(a) for _, a in done if a]}), flush=True)  # fmt: skip


def _start_writers(specs: list[dict]) -> list[subprocess.Popen]:
    """The writer processes, each ready to send (its bodies made) when this returns."""
    procs = [subprocess.Popen([sys.executable, "-c", WRITER], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True) for _ in specs]  # fmt: skip
    for p, spec in zip(procs, specs, strict=True):
        p.stdin.write(json.dumps(spec) + "\n")
        p.stdin.flush()
    for p in procs:
        if p.stdout.readline().strip() != "ready":
            for q in procs:
                q.kill()
            raise RuntimeError(f"a writer process exited with {p.wait()} before it was ready")
    return procs


def _results(procs: list[subprocess.Popen], timeout_s: float) -> tuple[list, list]:
    """Every writer's outcomes and acks, once it has finished."""
    outcomes, acks = [], []
    for p in procs:
        out, _ = p.communicate(timeout=timeout_s)
        if p.returncode != 0:
            raise RuntimeError(f"a writer process exited with {p.returncode}")
        got = json.loads(out)
        outcomes += [Outcome(**o) for o in got["outcomes"]]
        acks += [Ack(**a) for a in got["acks"]]
    return outcomes, acks


def writers_drill(catalog: Catalog, writers: int = 4, uploads: int = 50, shared: int = 5,
                  targets: int = 2, servers: list[Server] | None = None) -> dict:  # fmt: skip
    """`writers` processes, each with `uploads` concurrent POST /models spread over both
    replicas (targets=1: all to the first, so the other only follows; retried after a 503, as
    the SDK does). Then every acknowledged model must be in the database and served by both
    replicas at its version; its convergence is the time from the ack until the other replica
    listed it (Watcher), which must be under CONVERGENCE_BOUND_S."""
    with serving(catalog, "writers", servers) as servers:
        urls = [s.url for s in servers]
        procs = _start_writers([{"urls": urls, "jobs": writer_jobs(w, uploads, shared, targets)}
                                for w in range(writers)])  # fmt: skip
        watcher = Watcher(servers, "chair").start()
        try:
            started = time.monotonic()
            for p in procs:
                p.stdin.write("go\n")
                p.stdin.flush()
            outcomes, acks = _results(procs, 2 * UPLOAD_DEADLINE_S + 60)
            duration = time.monotonic() - started
            watcher.wait_for(acks, CONVERGENCE_BOUND_S + 5.0)
        finally:
            watcher.stop()
            for p in procs:
                if p.poll() is None:
                    p.kill()
        delays = [_delay(watcher, a) for a in acks]
        lost = missing_acks(acks, servers, catalog.url)
        consistent = until_consistent(servers, catalog.url, ["chair"])
    seen = sorted(d for d in delays if d is not None)
    r = {
        "drill": "catalog_writers" if targets > 1 else "catalog_writers_one",
        "replicas": len(servers),
        "targets": targets,
        "writers": writers,
        "uploads_per_writer": uploads,
        "uploads": writers * uploads,
        "acknowledged": len(acks),
        "replaced": sum(a.replaced for a in acks),
        "duration_s": round(duration, 2),
        "bound_s": CONVERGENCE_BOUND_S,
        "never_served": len(delays) - len(seen),
        "over_bound": sum(d is None or d > CONVERGENCE_BOUND_S for d in delays),
        "poll_s": round(statistics.median(watcher.rounds), 4) if watcher.rounds else None,
        "consistent_after_s": consistent,
        **figures(outcomes, lost),
    }
    if seen:
        r |= {f"convergence_{name}_s": round(quantile(seen, q), 4)
              for name, q in (("p50", 0.5), ("p99", 0.99), ("max", 1.0))}  # fmt: skip
    r["problems"] = common_problems(r) + [f"{r[k]} {what}" for k, what in (
        ("unanswered", "uploads without an answer"),
        ("over_bound", f"writes not served by the other replica within {CONVERGENCE_BOUND_S} s"),
    ) if r[k]]  # fmt: skip
    if not acks:
        r["problems"].append("no upload was acknowledged")
    return r


def _delay(watcher: Watcher, ack: Ack) -> float | None:
    """Seconds from the ack until the other replica served its version (0: it did before the
    writer had the answer); None: never."""
    at = watcher.served_at(1 - ack.replica, ack)
    return None if at is None else max(0.0, at - ack.at)


# -- catalog_kill ------------------------------------------------------------------------------
