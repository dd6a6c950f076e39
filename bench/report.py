"""The benchmark's report as Markdown, what `corsair bench` prints: the machine it ran on, then a
table per measurement (HTTP sequential and under load, in process, encoder, memory)."""

import os
import platform

from bench.http_timing import STAGES
from bench.inprocess import SUCCESS_DEG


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
    names = {
        "corsair": "corsair (symmetry-aided + ICP)",
        "open3d": "Open3D FPFH + RANSAC 100k",
        "open3d-icp": "Open3D FPFH + RANSAC 100k + ICP",
        "fgr-icp": "Open3D FPFH + FGR + ICP",
    }
    for key, row in report["in_process"].items():
        lines.append(
            f"| {names[key]} | {row['median_ms']} | {_per_category(row)} "
            f"| {row['success_rate']:.0%} | {row['median_rre_deg']} |"
        )
    lines += [
        "",
        f"Time ratio corsair / Open3D RANSAC + ICP: {report['ratio_ours_over_open3d']:.2f} (the "
        "methods take turns on each pair). Every time includes "
        "the query's features (corsair: its category's extractor; Open3D: FPFH); Open3D's also "
        "the CAD model's (corsair reads them from the index). The +ICP rows polish with "
        "corsair's ICP budget and reach (20 steps, pairs within 2 voxels).",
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
