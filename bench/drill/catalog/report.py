"""The catalog drills' table, between the catalog markers of docs/reliability.md."""

from __future__ import annotations

from pathlib import Path

from bench.drill.catalog.common import DOC_BEGIN, DOC_END
from bench.drill.report import fill_block


def table(results: dict) -> str:
    """The catalog drills' figures as a Markdown table, one row per drill (as report.py's)."""
    rows = [
        "| drill | what | tried | accepted | rejected (503) | failed | lost | other figures |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for name, r in results["drills"].items():
        what, extra = _describe(name, r)
        rows.append(f"| {name} | {what} | {r['tried']} | {r['accepted']} | {r['rejected']} | "
                    f"{r['failed']} | {r['lost']} | {extra} |")  # fmt: skip
    return "\n".join(rows)


def _describe(name: str, r: dict) -> tuple[str, str]:
    if name.startswith("catalog_writers"):
        where = f"over {r['replicas']}" if r["targets"] > 1 else f"to 1 of {r['replicas']}"
        return (
            f"{r['writers']} writer processes x {r['uploads_per_writer']} concurrent POST /models "
            f"{where} replicas",
            f"{r['acknowledged']} acknowledged ({r['replaced']} replacing a model) in "
            f"{r['duration_s']} s; served by the other replica after p50 "
            f"{r.get('convergence_p50_s')} s, p99 {r.get('convergence_p99_s')} s, max "
            f"{r.get('convergence_max_s')} s ({r['over_bound']} over {r['bound_s']} s; listing "
            f"polled every {r['poll_s']} s); replicas equal to the database after "
            f"{r['consistent_after_s']} s",
        )
    if name == "catalog_kill":
        return (
            "POST /models to 2 replicas, SIGKILL one mid-upload, restart",
            f"{r['kills']} kills; {r['acknowledged']} acknowledged "
            f"({r['acknowledged_before_kill']} before a kill), {r['cut_off']} cut off by a kill "
            f"(of which {r['committed_anyway']} committed anyway); restart {r['restart_s']} s; "
            f"replicas equal to the database after {r['consistent_after_s']} s",
        )
    if name == "catalog_db_restart":
        modes = "; ".join(
            f"{mode}: down {m['outage_s']} s, a 2xx upload after "
            f"{' / '.join(str(s) for s in m['recovery_s'])} s, replicas equal to the database "
            f"after {m['consistent_after_s']} s, during the outage /ready "
            f"{_counts(m, '/ready')} and /health {_counts(m, '/health')}"
            for mode, m in r["modes"].items()
        )
        return ("POST /models + /register on 2 replicas, PostgreSQL stopped and started",
                f"{r['acknowledged']} acknowledged; {modes}")  # fmt: skip
    return (
        f"{r['at_once']} POST /models at once creating one new category on 2 replicas",
        f"{r['rounds']} rounds; {r['conflicts']} answered 409; rounds without exactly one "
        f"creator {r['rounds_without_one_creator']}; replicas equal to the database after "
        f"{r['consistent_after_s']} s",
    )


def _counts(m: dict, path: str) -> str:
    counts = m["probes"].get("down", {}).get(path, {})
    return ", ".join(f"{status} x{n}" for status, n in sorted(counts.items())) or "unprobed"


def write_doc(doc: Path, results: dict, command: str) -> None:
    """The table between DOC_BEGIN and DOC_END of `doc`, as report.write_doc fills its own."""
    fill_block(doc, results, command, table(results), DOC_BEGIN, DOC_END)
