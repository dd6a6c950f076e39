"""The drills' figures as a Markdown table, one row per drill, and that table written between the
drill markers of a document (docs/reliability.md)."""

from __future__ import annotations

from pathlib import Path

DOC_BEGIN, DOC_END = "<!-- drill:begin -->", "<!-- drill:end -->"


def table(results: dict) -> str:
    """The figures as a Markdown table, one row per drill."""
    rows = [
        "| drill | what | tried | accepted | rejected (503) | failed | lost | other figures |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    what = {
        "load": "POST /register at 2x capacity",
        "fleet": "16 SDK clients, POST /register back to back",
        "fleet_raw": "16 raw httpx clients (no retries), POST /register back to back",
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
            "fleet": lambda r: (f"{r['requests_per_client']} each, deadline {r['deadline_s']} s; "
                                f"p50 {r.get('p50_s')} s, p99 {r.get('p99_s')} s; served "
                                f"{r['served_rps']}/s{_steady(r)}; {r['retried_503']:.0f} 503s "
                                f"retried by the SDK ({r['displaced']:.0f} displaced)"),
            "fleet_raw": lambda r: (f"{r['duration_s']} s; served {r['served_rps']}/s"
                                    f"{_steady(r)}; Retry-After {r['retry_after_min_s']}-"
                                    f"{r['retry_after_max_s']} s; p50 {r.get('p50_s')} s, p99 "
                                    f"{r.get('p99_s')} s of the accepted"),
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


def _steady(r: dict) -> str:
    """The served rate per second of the run: min / median / max, when it lasted a second."""
    if "served_rps_min" not in r:
        return ""
    return (f" (per second: min {r['served_rps_min']:g}, median {r['served_rps_median']:g}, "
            f"max {r['served_rps_max']:g})")  # fmt: skip


def write_doc(doc: Path, results: dict, command: str) -> None:
    fill_block(doc, results, command, table(results), DOC_BEGIN, DOC_END)


def fill_block(doc: Path, results: dict, command: str, table_md: str, begin: str, end: str):
    """Replace what lies between the markers `begin` and `end` of `doc` with the command, the
    date, the machine and `table_md`."""
    text = doc.read_text()
    if begin not in text or end not in text:
        raise SystemExit(f"{doc} has no {begin} ... {end} block to fill")
    m = results["machine"]
    block = (
        f"{begin}\n`{command}`, {results['date']}, on {m['cpus']} CPUs ({m['platform']}, "
        f"Python {m['python']}):\n\n{table_md}\n{end}"
    )
    head, rest = text.split(begin, 1)
    doc.write_text(head + block + rest.split(end, 1)[1])
