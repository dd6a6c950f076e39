"""Queries whose size differs from their CAD model's: registration with "scale": "estimate" beside
the rigid "fixed", on the held-out shapes of `corsair eval`.

    python -m bench.eval.scale [--data DIR] [--queries 20] [--draws 1] [--seed 0]

The cases are `corsair eval`'s (bench/eval/tables.py make_cases, the same seeds): Table I's full
shapes against a random one of their P_G, Table II's partial noisy views against the GT most
similar model and the top-1 retrieved one, all under their random poses, registered by ours
w/ sym + ICP (top_k=1). Each case runs four ways:

- unscaled, fixed: `corsair eval`'s own answer;
- unscaled, estimate: what estimating costs a query that needed none;
- scaled, estimate: the query multiplied by a factor f, log-uniform in [0.5, 2] (its own seeded
  stream per case), and s estimated within the default prior [0.5, 2];
- scaled, fixed: the same scaled query, rigid: the problem.

RRE is against the pose nearest the estimate among the shape's symmetries, as the eval scores
it. The scale error is |s / f - 1| (f = 1 unscaled): the shapes are each normalised to a unit
bounding-box diagonal, so s = 1 is the dataset's size of the model in the unscaled query. The
equivariance error |s(f q) / (f s(q)) - 1| compares the same query estimated scaled and
unscaled: it does not depend on the two instances' own sizes.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.eval import metrics
from bench.eval.category_free import split_and_pipeline
from bench.eval.data import default_data
from bench.eval.database import shape_symmetries
from bench.eval.runner import machine, placed_chamfer
from bench.eval.tables import RRE_DEG, make_cases, score

log = logging.getLogger("corsair.eval")
RANGE = (0.5, 2.0)
CONDITIONS = (
    ("unscaled", "fixed"),
    ("unscaled", "estimate"),
    ("scaled", "estimate"),
    ("scaled", "fixed"),
)


def factor(seed: int, cat_no: int, case) -> float:
    """The case's scale factor, log-uniform in RANGE, from its own stream."""
    rng = np.random.default_rng([seed, cat_no, case.draw, case.table == "I", 9, hash_id(case)])
    return float(np.exp(rng.uniform(np.log(RANGE[0]), np.log(RANGE[1]))))


def hash_id(case) -> int:
    """A stable integer of the query's id (Python's hash of a string varies per process)."""
    return int.from_bytes(case.query_id.encode()[-8:].rjust(8, b"\0"), "little") % (2**31)


def solve(pipeline, case, points, mode: str, seed: int):
    """Ours w/ sym + ICP, top_k=1: (cad_id, found, R, p, s, ms)."""
    start = time.perf_counter()
    reg = pipeline.register(points, case.category, case.cad_id, top_k=1, seed=seed,
                            refine=True, scale=mode)  # fmt: skip
    ms = 1000 * (time.perf_counter() - start)
    r = reg.best.result
    return reg.best.cad_id, r.found, r.rotation, r.translation, r.scale, ms


def run(data: Path | None, queries: int, database: int, draws: int, seed: int) -> dict:
    started = time.perf_counter()
    splits, pipeline = split_and_pipeline(data, database, queries, seed)
    cad_points = {(s.category, x.shape_id): x.xyz for s in splits for x in s.database}
    symmetries = shape_symmetries(splits)
    cases = [
        (i, c)
        for i, s in enumerate(splits)
        for c in make_cases(s, placed_chamfer(s), seed, i, 5_000, 0.005, draws)
    ]
    log.info("%d cases x %d conditions ...", len(cases), len(CONDITIONS))
    rows: dict[tuple, dict] = {}
    for n, (cat_no, case) in enumerate(cases):
        f = factor(seed, cat_no, case)
        row = rows.setdefault((case.table, case.cad_role, case.category), {"n": 0})
        row["n"] += 1
        estimated = {}
        for size, mode in CONDITIONS:
            true_s = f if size == "scaled" else 1.0
            posed = replace(case, points=(case.points * np.float32(true_s)).astype(np.float32),
                            translation=case.translation * true_s)  # fmt: skip
            cad_id, found, rot, trans, s, ms = solve(pipeline, posed, posed.points, mode, seed)
            key = (case.category, cad_id)
            order, centre = metrics.either_symmetry(
                symmetries[key], symmetries[case.category, case.query_id]
            )
            pose = _Pose(cad_id, found, rot, trans)
            record = score(posed, pose, cad_points[key] * s, order, centre * s)
            rre = np.inf if record["rre_deg"] is None else record["rre_deg"]
            cell = row.setdefault(f"{size} {mode}", {"rre": [], "ms": [], "scale_error": []})
            cell["rre"].append(rre)
            cell["ms"].append(ms)
            if found:
                cell["scale_error"].append(abs(s / true_s - 1))
                if mode == "estimate":
                    estimated[size] = s
        if len(estimated) == 2:  # the same query sized twice: free of the instances' sizes
            ratio = estimated["scaled"] / (f * estimated["unscaled"])
            row.setdefault("equivariance", []).append(abs(ratio - 1))
        if (n + 1) % 10 == 0 or n + 1 == len(cases):
            log.info("%d / %d cases, %.0f s", n + 1, len(cases), time.perf_counter() - started)
    return {
        "config": {
            "data": str(data),
            "queries": queries,
            "database": database,
            "draws": draws,
            "seed": seed,
            "range": list(RANGE),
        },  # fmt: skip
        "machine": machine(),
        "rows": [
            {"table": t, "cad_role": role, "category": c, **summarise(row)}
            for (t, role, c), row in sorted(rows.items())
        ],
        "wall_s": round(time.perf_counter() - started, 1),
    }


class _Pose:
    """What tables.score reads of a pose."""

    def __init__(self, cad_id, found, rotation, translation):
        self.cad_id, self.found, self.rotation, self.translation = (
            cad_id,
            found,
            rotation,
            translation,
        )
        self.ms, self.others = 0.0, ()


def summarise(row: dict) -> dict:
    out = {"n": row["n"]}
    for size, mode in CONDITIONS:
        cell, name = row[f"{size} {mode}"], f"{size}_{mode}"
        rre = np.asarray(cell["rre"])
        for t in RRE_DEG[:2]:
            out[f"{name}_rre_le_{t:g}_pct"] = round(100 * float(np.mean(rre <= t)), 1)
        out[f"{name}_median_ms"] = round(float(np.median(cell["ms"])), 1)
        if mode == "estimate":
            err = np.asarray(cell["scale_error"]) if cell["scale_error"] else np.array([np.nan])
            out[f"{name}_scale_error_median_pct"] = round(100 * float(np.median(err)), 2)
            out[f"{name}_scale_error_p90_pct"] = round(100 * float(np.percentile(err, 90)), 2)
    eq = np.asarray(row.get("equivariance") or [np.nan])
    out["equivariance_error_median_pct"] = round(100 * float(np.median(eq)), 2)
    return out


def markdown(result: dict) -> str:
    lines = [
        "| table, model | category | unscaled fixed | unscaled estimate | scaled estimate "
        "| scaled fixed | scale error, unscaled (median / p90) | scaled (median / p90) "
        "| equivariance error (median) | median ms, fixed / estimate |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        acc = [
            f"{r[f'{a}_{b}_rre_le_5_pct']} / {r[f'{a}_{b}_rre_le_15_pct']}" for a, b in CONDITIONS
        ]
        err = [
            f"{r[f'{a}_estimate_scale_error_{q}_pct']}%" for a in ("unscaled", "scaled")
            for q in ("median", "p90")
        ]  # fmt: skip
        err = [f"{err[0]} / {err[1]}", f"{err[2]} / {err[3]}"]
        lines.append(
            f"| {r['table']}, {r['cad_role']} | {r['category']} ({r['n']}) | "
            + " | ".join(acc + err)
            + f" | {r['equivariance_error_median_pct']}%"
            + f" | {r['unscaled_fixed_median_ms']} / {r['unscaled_estimate_median_ms']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m bench.eval.scale",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--data", type=Path, default=None, help="default: ShapeNet PC15k if present"
    )
    parser.add_argument("--queries", type=int, default=20)
    parser.add_argument("--database", type=int, default=50)
    parser.add_argument("--draws", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="also write the numbers here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    data = args.data if args.data is not None else default_data()
    result = run(data, args.queries, args.database, args.draws, args.seed)
    print(markdown(result))
    print(f"\n{result['wall_s']} s on {result['machine']['cpu_count']} cores")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
