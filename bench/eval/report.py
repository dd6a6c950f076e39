"""The outputs of `corsair eval`: results.json (every number), report.md (the tables) and PNG
pictures (the RRE cumulative distribution as in the paper's Fig. 5, and a few alignments)."""

import json
from pathlib import Path

import numpy as np

from bench.eval import paper
from bench.eval.figures import plot_alignment, plot_rre_cdf
from bench.eval.methods import CLASSICAL
from bench.eval.tables import (
    D2,
    FULL,
    GT_SIMILAR,
    OURS,
    PARTIAL,
    RANDOM_POSITIVE,
    RRE_DEG,
    RTE,
    TOP1,
)


def write(out: Path, result: dict, renders, cad_points: dict) -> None:
    """results.json, report.md, rre_cdf.png and alignment_*.png into out."""
    (out / "results.json").write_text(json.dumps(result, indent=1) + "\n")
    pictures = [plot_rre_cdf(out / "rre_cdf.png", result)]
    for i, (case, poses, errors) in enumerate(renders):
        path = out / f"alignment_{i}_{case.category}.png"
        pictures.append(plot_alignment(path, case, poses, errors, cad_points, result))
    (out / "report.md").write_text(markdown(result, [p.name for p in pictures]))


def _pct(row: dict, key: str) -> list[str]:
    return [f"{v:.1f}" for v in row[key].values()]


def _deg(value: float | None) -> str:
    return "failed" if value is None else f"{value:.1f}"


def _cells(values) -> str:
    return "| " + " | ".join(str(v) for v in values) + " |"


def _rows(table: list[dict], category: str, role: str) -> list[dict]:
    return [r for r in table if r["category"] == category and r["cad_role"] == role]


def _categories(result: dict) -> list[str]:
    return sorted({r["category"] for r in result["table1"]})


def table1_md(result: dict) -> list[str]:
    labels, lines = result["config"]["labels"], []
    head = [f"RRE<={t:g}°" for t in RRE_DEG] + [f"RTE<={t:g}" for t in RTE["I"]]
    for cat in _categories(result):
        rows = _rows(result["table1"], cat, RANDOM_POSITIVE)
        lines += [f"**{cat}** ({rows[0]['n'] if rows else 0} pairs, % of pairs)", ""]
        lines += [_cells(["method", *head, "median RRE °", "failed", "median ms"])]
        lines += ["|---" + "|---:" * (len(head) + 3) + "|"]
        for r in rows:
            lines.append(
                _cells(
                    [
                        labels[r["method"]],
                        *_pct(r, "rre_pct"),
                        *_pct(r, "rte_pct"),
                        _deg(r["median_rre_deg"]),
                        r["failed"],
                        f"{r['median_ms']:.0f}",
                    ]
                )
            )
        for name, values in paper.TABLE1.get(cat, {}).items():
            lines.append(_cells([f"*{paper.LABEL}: {name}*", *values, "-", "-", "-"]))
        lines.append("")
    return lines


def table2_md(result: dict) -> list[str]:
    labels, lines = result["config"]["labels"], []
    head = [f"RRE<={t:g}°" for t in RRE_DEG] + [f"RTE<={t:g}" for t in RTE["II"]]
    for cat in _categories(result):
        n = next((r["n"] for r in result["table2"] if r["category"] == cat), 0)
        lines += [f"**{cat}** ({n} partial views, % of views; SCD x 1e-2)", ""]
        lines += [
            _cells(["CAD model", "method", *head, "SCD", "median RRE °", "failed", "median ms"])
        ]
        lines += ["|---|---" + "|---:" * (len(head) + 4) + "|"]
        for role in (GT_SIMILAR, TOP1):
            for r in _rows(result["table2"], cat, role):
                scd = "-" if r["mean_scd"] is None else f"{100 * r['mean_scd']:.2f}"
                lines.append(
                    _cells(
                        [
                            role,
                            labels[r["method"]],
                            *_pct(r, "rre_pct"),
                            *_pct(r, "rte_pct"),
                            scd,
                            _deg(r["median_rre_deg"]),
                            r["failed"],
                            f"{r['median_ms']:.0f}",
                        ]
                    )
                )
        for (role, reg), values in paper.TABLE2.get(cat, {}).items():
            lines.append(
                _cells([f"*{role}*", f"*{paper.LABEL}: CORSAIR {reg}*", *values, "-", "-", "-"])
            )
        lines.append("")
    return lines


def _retrieval_labels(result: dict) -> dict[str, str]:
    """Table III's retrieval methods and their row labels, ours first; an older results.json
    has ours only, without a method key."""
    c = result["config"]
    ours = c.get("retrieval_labels", {}).get(OURS, f"ours ({c['features']})")
    labels = {OURS: f"{ours}, every variant"}
    if any(r.get("method") == D2 for r in result["table3"]):
        d2 = c.get("d2", {})
        params = f", {d2['pairs'] // 1000}k pairs, {d2['bins']} bins" if d2 else ""
        labels[D2] = c.get("retrieval_labels", {}).get(D2, "D2 shape distribution") + params
    return labels


def table3_md(result: dict) -> list[str]:
    cats = _categories(result)
    rows = {(r["category"], r["kind"], r.get("method", OURS)): r for r in result["table3"]}
    head = [x for c in cats for x in (f"{c} P@M %", f"{c} top-1 CD", f"{c} top-1 = GT %")]
    lines = [_cells(["method", "query", *head]), "|---|---" + "|---:" * len(head) + "|"]
    for method, label in _retrieval_labels(result).items():
        for kind in (FULL, PARTIAL):
            cells = []
            for c in cats:
                r = rows.get((c, kind, method))
                cells += (
                    ["-"] * 3
                    if r is None
                    else [
                        f"{r['precision_at_m_pct']:.1f}",
                        f"{r['top1_cd']:.4f}",
                        f"{r['top1_is_gt_pct']:.0f}",
                    ]
                )
            lines.append(_cells([label, kind, *cells]))
    chance = []
    for c in cats:
        r = rows.get((c, FULL, OURS))
        chance += (
            ["-"] * 3
            if r is None
            else [f"{r['chance_precision_at_m_pct']:.1f}", f"{r['chance_top1_cd']:.4f}", "-"]
        )
    lines.append(_cells(["random retrieval (chance, exact expectation)", "any", *chance]))
    lines.append(
        _cells(["Open3D FPFH + RANSAC", "-", *["n/a (no retrieval)"] + ["-"] * (len(head) - 1)])
    )
    for name, per_cat in paper.TABLE3.items():
        cells = [x for c in cats for x in (*per_cat.get(c, ("-", "-")), "-")]
        lines.append(_cells([f"*{paper.LABEL}: {name}*", "full shape, random pose", *cells]))
    return lines


def failures_md(result: dict) -> list[str]:
    """Per Table I/II row: how the poses with RRE > 15° are wrong (tables.failure_modes)."""
    labels = result["config"]["labels"]
    lines = [
        _cells(["table", "CAD model", "category", "method", "RRE > 15°", "up axis off > 15°",
                "of which upside down (> 150°)", "upright, turned about up", "no pose",
                "the truth fits worse", "a right pose among other_poses"]),
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]  # fmt: skip
    groups = (("I", "table1", (RANDOM_POSITIVE,)), ("II", "table2", (GT_SIMILAR, TOP1)))
    for name, key, roles in groups:
        for cat in _categories(result):
            for role in roles:
                for r in _rows(result[key], cat, role):
                    f = r.get("failure_modes")
                    if f is None:
                        continue
                    lines.append(
                        _cells(
                            [
                                name,
                                role,
                                cat,
                                labels[r["method"]],
                                f"{f['wrong']} of {r['n']}",
                                f["tilted"],
                                f["upside_down"],
                                f["turned"],
                                f["not_found"],
                                f.get("truth_fits_worse", "-"),
                                f.get("right_among_other_poses", "-")
                                if r["method"] not in CLASSICAL
                                else "-",
                            ]
                        )  # fmt: skip
                    )
    return lines if len(lines) > 2 else []


def timing_md(result: dict) -> list[str]:
    labels = result["config"]["labels"]
    groups = [("I", RANDOM_POSITIVE), ("II", GT_SIMILAR), ("II", TOP1)]
    lines = [
        _cells(["method", "Table I", "Table II, GT model", "Table II, top-1 (with retrieval)"]),
        "|---|---:|---:|---:|",
    ]
    for key, label in labels.items():
        cells = []
        for table, role in groups:
            ms = [
                r["ms"]
                for r in result["records"]
                if r["method"] == key and r["table"] == table and r["cad_role"] == role
            ]
            cells.append(f"{np.median(ms):.0f}" if ms else "-")
        lines.append(_cells([label, *cells]))
    retrieval = [r["ms"] for r in result["retrievals"] if r.get("method", OURS) == OURS]
    d2 = [r["ms"] for r in result["retrievals"] if r.get("method") == D2]
    if retrieval:
        lines += [
            "",
            f"Retrieval alone (encode + search, k = M): median {np.median(retrieval):.0f} ms.",
        ]
    if d2:
        lines += [
            "",
            f"D2 retrieval (the query's histogram + L1 to every database model's, precomputed): "
            f"median {np.median(d2):.1f} ms.",
        ]
    return lines


def _seen_queries(extractors: dict) -> list[str]:
    """A warning for each encoder fit on every real shape of its category (a final fit): on
    its own data these queries were trained on, so the numbers are not held-out ones."""
    fitted = [
        cat
        for cat, e in extractors.items()
        if (e.get("training") or {}).get("data", {}).get("final_fit")
    ]
    if not fitted:
        return []
    return [
        "",
        f"**Not held out:** the {', '.join(fitted)} encoder(s) were fit on every real shape of "
        "their category (a final fit, `training.data.final_fit` in the manifest); if these "
        "queries are among those shapes, training has seen them. `corsair eval --encoders "
        "model/artifacts/split` scores the encoders trained without the PC15k queries.",
    ]


def markdown(result: dict, pictures: list[str]) -> str:
    c, m = result["config"], result["machine"]
    features = "; ".join(
        f"{cat} {e['name']} v{e['version']} (voxel {e['voxel_size']})"
        for cat, e in c["extractors"].items()
    )
    lines = [
        "# corsair eval",
        "",
        f"Data: {c['data']}; per category {c['database']} database models and {c['queries']} "
        f"held-out queries, {c['draws']} random pose(s) and view(s) each; seed {c['seed']}; "
        f"{c['points']} query points; view noise "
        f"{c['noise']:g} x diagonal. Features: {features}. "
        + (
            "Gravity known: ours is given each query's true up direction and searches the "
            "yaw about it only (Open3D is not). "
            if c.get("gravity")
            else ""
        )
        + "Symmetry for the RRE: "
        + ", ".join(
            f"{k}: {v}" + _orders(c.get("rotation_orders", {}).get(k))
            for k, v in c["symmetry"].items()
        )
        + ".",
        f"Machine: {m['cpu_count']} cores, {m['processor']}, Python {m['python']}, Open3D "
        f"{m['open3d']}; load average {m['load_average_at_start']} at start, "
        f"{m['load_average_at_end']} at end. Wall time {result['wall_s']:.0f} s.",
        *_seen_queries(c["extractors"]),
        "",
        "Metric definitions: docs/evaluation.md. Rows in italics are the paper's published "
        "numbers, on its own data, for reference; they were not measured here.",
        "",
        "## Table I: full shapes, random SO(3) pose, a random one of the 10% most similar",
        "",
        *table1_md(result),
        "## Table II: partial noisy views, random SO(3) pose",
        "",
        "The paper's rows are Scan2CAD (real scans); its SCD sums squared distances, ours is a "
        "mean distance, so the SCD columns are not comparable.",
        "",
        *table2_md(result),
        "## Table III: retrieval (Precision@M, M = 10% of the database; top-1 Chamfer distance)",
        "",
        "Ours (the served retrieval: the global descriptor's shortlist, re-ranked by aligned "
        "Chamfer distance unless `retrieval.rerank_pool` is 0) and the classical D2 shape "
        "distribution (histogram of random point-pair distances, L1), on the same queries and "
        "database.",
        "",
        *table3_md(result),
        "",
        *_section(
            "## How the wrong poses are wrong",
            "The CAD model's up axis in the query frame (R @ +y) against the truth's: off by "
            "more than 15° is a model lying on its side or upside down, which knowing gravity "
            "(`up`, `--gravity`) rules out; within 15° it is upright and turned about up. "
            "*The truth fits worse* counts the wrong poses whose true pose, given the same "
            "ICP polish, has a higher SCD than the answer: between these two instances the "
            "truth is not the best fit, so no search that picks the lowest SCD would return "
            "it. Only the rows with ICP polish their answers too; in the others the count is a "
            "lower bound. The last column counts the wrong answers with a right pose "
            "(RRE <= 15°) among the `other_poses` that /register returns with them, for a "
            "caller that can tell them apart.",
            failures_md(result),
        ),
        "## Time per call, median ms (same pairs, interleaved)",
        "",
        *timing_md(result),
        "",
        f"Paper: {paper.TIMING}.",
        "",
        "## Pictures",
        "",
        *[f"![{p}]({p})" for p in pictures],
        "",
    ]
    return "\n".join(lines)


def _section(title: str, text: str, table: list[str]) -> list[str]:
    """A titled report section with its table, or nothing when the table is empty."""
    return [title, "", text, "", *table, ""] if table else []


_ORDER_NAMES = {"1": "none", "2": "half turn", "4": "quarter turns", "0": "round"}


def _orders(counts: dict | None) -> str:
    """' (database: 20 none, 25 half turn; queries: ...)' from
    {"database": {"1": 20, "2": 25}, "queries": {...}}."""
    if not counts:
        return ""
    parts = [
        f"{part}: " + ", ".join(f"{n} {_ORDER_NAMES.get(o, o)}" for o, n in orders.items())
        for part, orders in counts.items()
    ]
    return f" ({'; '.join(parts)})"
