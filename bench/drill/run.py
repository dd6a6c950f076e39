"""Reliability drills against a real `corsair serve` on loopback: load, fleet, fleet_raw, soak,
reload, kill, term; with --catalog instead, the catalog drills of two replicas on one PostgreSQL
catalog (bench/drill/catalog/): catalog_writers (and catalog_writers_one, every write to one
replica), catalog_kill, catalog_db_restart, catalog_create_race.

    corsair drill --requests 2000 --out docs/reliability.json --doc docs/reliability.md
    corsair drill --catalog --doc docs/reliability.md

(`make drill` is the first; `python -m bench.drill` takes the same arguments.)

Every drill returns a dict of figures: requests tried, accepted (2xx), rejected (503 with
Retry-After), failed (any other answer) and lost (no answer at all; for the kill drill: a model
acknowledged with 2xx that is missing after the restart). The command writes them as JSON and,
with --doc, as the table between the drill markers of docs/reliability.md. The tests in
tests/reliability run the same drills, smaller, and assert on the same figures.

Only the loopback interface is used; each drill starts its own server on a free port, on its own
copy of a generated index (8 chairs, 8 tables), and stops it. A catalog drill starts its own
PostgreSQL (bench/pgserver.py) with that index in a database, and its replicas on it; its
figures go between the catalog markers of the document, and each says what made it fail
(`problems`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from bench import pgserver
from bench.drill import catalog
from bench.drill.faults import kill_drill, reload_drill, term_drill
from bench.drill.fleet import fleet_drill, raw_fleet_drill
from bench.drill.load import load_drill, soak_drill
from bench.drill.report import table, write_doc
from bench.drill.server import Server, build_index, start_server


def _fresh(base: Path, name: str, index: Path) -> Path:
    return Path(shutil.copytree(index, base / name / "index"))


def run_all(
    requests: int, load_seconds: float, kills: int, work: Path, fleet_requests: int = 200
) -> dict:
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
        ("fleet", lambda: with_server("fleet",
                                      lambda s, _: fleet_drill(s, requests=fleet_requests))),
        ("fleet_raw", lambda: with_server("fleet_raw",
                                          lambda s, _: raw_fleet_drill(s, seconds=load_seconds))),
        ("soak", lambda: with_server("soak", lambda s, _: soak_drill(s, requests=requests))),
        ("reload", lambda: with_server("reload", lambda s, d: reload_drill(s, d),
                                       reload_interval_s=0.2)),
        ("kill", lambda: kill_drill(_fresh(work, "kill", index), work / "kill.log", rounds=kills)),
        ("term", lambda: with_server("term", lambda s, _: term_drill(s))),
    ]  # fmt: skip
    return _run_each(drills)


def run_catalog(writers: int, uploads: int, kills: int, work: Path) -> dict:
    """The catalog drills, each on its own PostgreSQL seeded with the generated index."""
    why = pgserver.missing()
    if why:
        raise SystemExit(f"the catalog drills need PostgreSQL: {why}")
    index = build_index(work / "built")

    def on_catalog(name: str, drill: Callable[[catalog.Catalog], dict]) -> Callable[[], dict]:
        def run() -> dict:
            with catalog.seeded_catalog(index, work / name) as seeded:
                return drill(seeded)

        return run

    return _run_each([
        ("catalog_writers", on_catalog("writers", lambda c: catalog.writers_drill(
            c, writers=writers, uploads=uploads))),
        # The same writes all to one replica: the other only follows, with no upload of its own.
        ("catalog_writers_one", on_catalog("writers_one", lambda c: catalog.writers_drill(
            c, writers=writers, uploads=uploads, targets=1))),
        ("catalog_kill", on_catalog("kill", lambda c: catalog.kill_drill(c, rounds=kills))),
        ("catalog_db_restart", on_catalog("db_restart", catalog.db_restart_drill)),
        ("catalog_create_race", on_catalog("create_race", catalog.create_race_drill)),
    ])  # fmt: skip


def _run_each(drills: list[tuple[str, Callable[[], dict]]]) -> dict:
    results = {}
    for name, drill in drills:
        print(f"drill {name} ...", file=sys.stderr, flush=True)
        results[name] = drill()
        print(json.dumps(results[name]), file=sys.stderr, flush=True)
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=2000, help="soak drill: /retrieve count")
    parser.add_argument("--load-seconds", type=float, default=10.0,
                        help="load and fleet_raw drills' duration")  # fmt: skip
    parser.add_argument("--fleet-requests", type=int, default=200,
                        help="fleet drill: registrations per SDK client (16 clients)")  # fmt: skip
    parser.add_argument("--kills", type=int, default=5, help="kill drills: SIGKILLs")
    parser.add_argument("--catalog", action="store_true",
                        help="run the catalog drills (PostgreSQL, 2 replicas) instead")  # fmt: skip
    parser.add_argument("--writers", type=int, default=4, help="catalog_writers: writer processes")
    parser.add_argument("--uploads", type=int, default=50,
                        help="catalog_writers: concurrent uploads per writer")  # fmt: skip
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    parser.add_argument("--doc", type=Path, help="fill the drill block of this Markdown file")
    args = parser.parse_args(argv)
    command = "corsair drill " + " ".join(argv if argv is not None else sys.argv[1:])
    with tempfile.TemporaryDirectory(prefix="corsair-drill-") as tmp:
        if args.catalog:
            drills = run_catalog(args.writers, args.uploads, args.kills, Path(tmp))
        else:
            drills = run_all(
                args.requests, args.load_seconds, args.kills, Path(tmp), args.fleet_requests
            )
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
    if args.catalog:
        if args.doc:
            catalog.write_doc(args.doc, results, command)
        print(catalog.table(results))
        return 1 if any(r["problems"] for r in drills.values()) else 0
    if args.doc:
        write_doc(args.doc, results, command)
    print(table(results))
    bad = [n for n, r in drills.items()
           if r["server_errors"] or r["failed"] or (r["lost"] if n != "kill" else r["lost_models"])
           or r.get("broken_restarts")]  # fmt: skip
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
