"""What every catalog drill shares: the seeded database, the replicas, uploads, what the
database and each replica hold, and the figures."""

from __future__ import annotations

import json
import random
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import psycopg

from bench.drill.server import Server, start_server
from bench.drill.traffic import Outcome, send, tally
from bench.pgserver import LocalPostgres
from model.shapes import generate
from service.api.points import encode_points

CONVERGENCE_BOUND_S = 2.0  # the target: a write served by every replica within this
CATCH_UP_S = 30.0  # the longest wait for the replicas to serve what the database holds
RECOVERY_BOUND_S = 30.0  # the longest wait for a 2xx upload after PostgreSQL is back
UPLOAD_DEADLINE_S = 120.0  # catalog_writers: how long an upload is retried after 503s
UPLOAD_POINTS = 2000  # per uploaded model: cheap to encode
FOLLOW_RETRY_S = 0.2  # CORSAIR_RELOAD_INTERVAL_S: the change follower's reconnect interval
POLL_S = 0.02  # the convergence watcher's pause between two listings of a replica
PROBE_S = 0.25  # catalog_db_restart: /ready and /health polled this often
RETRY_PAUSE_S = 0.2  # catalog_db_restart: pause after a refusal (finer than Retry-After)
DOC_BEGIN, DOC_END = "<!-- drill:catalog:begin -->", "<!-- drill:catalog:end -->"


@dataclass
class Catalog:
    """A throwaway PostgreSQL server and the URL of its seeded database."""

    pg: LocalPostgres
    url: str
    index_dir: Path  # the seed; `corsair serve --index` gets it, the URL overrides it
    work: Path  # where the replicas' logs go

    def replica(self, name: str) -> Server:
        """`corsair serve` on this catalog; its change follower reconnects every
        FOLLOW_RETRY_S."""
        return start_server(self.index_dir, self.work / f"{name}.log", catalog__url=self.url,
                            reload_interval_s=FOLLOW_RETRY_S)  # fmt: skip


@contextmanager
def seeded_catalog(index_dir: Path, work: Path, name: str = "corsair") -> Iterator[Catalog]:
    """A LocalPostgres with one database holding the catalog of `index_dir`; closed after."""
    from index.migrate import migrate

    pg = LocalPostgres.start()
    try:
        url = pg.create_database(name)
        migrate(index_dir, url)
        work.mkdir(parents=True, exist_ok=True)
        yield Catalog(pg, url, index_dir, work)
    finally:
        pg.close()


@contextmanager
def replicas(catalog: Catalog, name: str, n: int = 2) -> Iterator[list[Server]]:
    """`n` replicas started together, each warmed up by one upload; a drill may replace one
    (a restart). Stopped after."""
    with ThreadPoolExecutor(n) as pool:
        futures = [pool.submit(catalog.replica, f"{name}-{i}") for i in range(n)]
    servers = [f.result() for f in futures if f.exception() is None]
    try:
        for f in futures:
            f.result()  # a replica that did not start: raise, after stopping the others
        for i, server in enumerate(servers):  # the first upload's one-time costs, not measured
            with http_client(server.url) as client:
                tries, ack = upload(client, model_body(f"warm-up-{name}-{i}", seed=i), i, 60.0)
            if ack is None:
                raise RuntimeError(f"replica {i} refused its warm-up upload: {tries[-1]}")
        yield servers
    finally:
        for server in servers:
            server.stop()


@contextmanager
def serving(catalog: Catalog, name: str, servers: list[Server] | None) -> Iterator[list[Server]]:
    """`servers` as given (running, and left running: the tests share one pair between drills),
    or replicas started for this drill and stopped after it."""
    if servers is not None:
        yield servers
        return
    with replicas(catalog, name) as started:
        yield started


# -- requests and what the catalog holds -------------------------------------------------------


@dataclass(frozen=True)
class Ack:
    """A 2xx answer to POST /models: the model's version, and when the writer had it."""

    category: str
    cad_id: str
    version: int
    replica: int  # the index of the replica that answered
    at: float  # time.monotonic(): one clock for every process of the machine
    replaced: bool


def model_body(cad_id: str, seed: int, category: str = "chair") -> dict:
    points = generate("chair", seed).sample(UPLOAD_POINTS, seed=seed)
    return {"cad_id": cad_id, "category": category, "points": encode_points(points)}


def http_client(url: str, connections: int = 8) -> httpx.Client:
    """A new connection per request: a reset then means the server failed that request, not
    that a kept-alive connection had been closed after an earlier answer."""
    limits = httpx.Limits(max_connections=connections, max_keepalive_connections=0)
    return httpx.Client(base_url=url, timeout=120, limits=limits)


def upload(
    client: httpx.Client, body: dict, replica: int, retry_s: float = 0.0
) -> tuple[list[Outcome], Ack | None]:
    """POST /models; a 503 with Retry-After is tried again after it (jittered, as the SDK
    does) for up to `retry_s`. Every try's outcome, and the Ack of a 2xx."""
    deadline = time.monotonic() + retry_s
    outcomes = []
    while True:
        o = send(client, "POST", "/models", body)
        outcomes.append(o)
        if o.accepted:
            ack = Ack(o.body["category"], o.body["cad_id"], o.body["version"], replica,
                      time.monotonic(), o.body["result"] == "replaced")  # fmt: skip
            return outcomes, ack
        if not o.rejected or time.monotonic() > deadline:
            return outcomes, None
        time.sleep(float(o.retry_after) * random.uniform(1.0, 1.5))


def listed(client: httpx.Client, category: str) -> dict[str, int]:
    """cad_id -> version of what a replica serves in `category` ({}: no such category)."""
    found: dict[str, int] = {}
    while True:
        params = {"category": category, "offset": len(found), "limit": 1000}
        r = client.get("/models", params=params)
        if r.status_code == 404:
            return found
        r.raise_for_status()
        page = r.json()
        found |= {m["cad_id"]: m["version"] for m in page["models"]}
        if len(found) >= page["total"] or not page["models"]:
            return found


def stored(url: str) -> dict[tuple[str, str], int]:
    """(category, cad_id) -> version of every model in the catalog's `models` table."""
    with psycopg.connect(url) as conn:
        rows = conn.execute("SELECT category, cad_id, version FROM models").fetchall()
    return {(category, cad_id): version for category, cad_id, version in rows}


def until_consistent(servers: list[Server], url: str, categories: list[str],
                     timeout_s: float = CATCH_UP_S) -> float | None:  # fmt: skip
    """Seconds until every replica serves exactly the versions the database holds in
    `categories`; None if they did not within timeout_s."""
    start = time.monotonic()
    clients = [httpx.Client(base_url=s.url, timeout=30) for s in servers]
    try:
        while True:
            db = stored(url)
            want = {c: {i: v for (cat, i), v in db.items() if cat == c} for c in categories}
            try:
                if all(listed(client, c) == want[c] for c in categories for client in clients):
                    return round(time.monotonic() - start, 3)
            except httpx.HTTPError:
                pass
            if time.monotonic() - start > timeout_s:
                return None
            time.sleep(0.05)
    finally:
        for client in clients:
            client.close()


def missing_acks(acks: list[Ack], servers: list[Server], url: str) -> list[Ack]:
    """The acknowledged models that the database or a replica holds at an older version, or
    not at all."""
    db = stored(url)
    categories = sorted({a.category for a in acks})
    views = []
    for server in servers:
        with httpx.Client(base_url=server.url, timeout=30) as client:
            views.append({c: listed(client, c) for c in categories})
    return [a for a in acks if db.get((a.category, a.cad_id), 0) < a.version
            or any(v[a.category].get(a.cad_id, 0) < a.version for v in views)]  # fmt: skip


def figures(outcomes: list[Outcome], lost: list[Ack], allowed: tuple[int, ...] = ()) -> dict:
    """traffic.tally's figures, with lost = acknowledged models missing (tally's "no answer"
    is `unanswered`); an answer other than 2xx, a 503 with Retry-After or an `allowed` status
    is failed, the first few bodies in failed_bodies."""
    out = tally(outcomes)
    out["unanswered"] = out.pop("lost")
    bad = [o for o in outcomes if o.status is not None and not o.accepted and not o.rejected
           and o.status not in allowed]  # fmt: skip
    out["failed"] = len(bad)
    out["failed_bodies"] = [f"{o.status} {json.dumps(o.body)}"[:300] for o in bad[:3]]
    refused: dict[str, int] = {}
    for o in outcomes:
        if o.rejected:
            kind = ((o.body or {}).get("error") or {}).get("type", "?")
            refused[kind] = refused.get(kind, 0) + 1
    out["rejected_types"] = refused
    out["lost"] = len(lost)
    out["lost_ids"] = sorted(a.cad_id for a in lost)[:10]
    return out


def common_problems(r: dict) -> list[str]:
    problems = [f"{r[k]} {what}" for k, what in (
        ("failed", "answers other than 2xx or 503 with Retry-After"),
        ("lost", "acknowledged models missing from the database or a replica"),
    ) if r[k]]  # fmt: skip
    if r.get("consistent_after_s", 0) is None:
        problems.append(f"the replicas did not serve what the database holds in {CATCH_UP_S} s")
    return problems


# -- catalog_writers ---------------------------------------------------------------------------
