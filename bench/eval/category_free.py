"""Requests that name no category, on the held-out shapes of `corsair eval`: how often the chosen
category is right, and the registration accuracy beside the same requests with the category
given.

    python -m bench.eval.category_free [--data DIR] [--queries 20] [--draws 3] [--seed 0]
    python -m bench.eval.category_free --database-loo     # how the category score was chosen

The cases are `corsair eval`'s (bench/eval/tables.py make_cases, the same seeds): the partial
noisy views of Table II and the full shapes of Table I under their random poses, each
registered with the top-1 retrieved model (top_k=1, as `corsair eval` runs ours), once with the
category named and once without. A case whose chosen category is wrong counts as a wrong pose.

--database-loo scores categories on the database shapes instead, each left out of its own
category in turn and posed (and viewed) as the queries are: the split on which the category
score (service/retrieval/categories.py) was chosen, disjoint from the queries.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.eval import metrics
from bench.eval.data import default_data
from bench.eval.database import (
    fresh_index,
    load,
    pipelines,
    shape_symmetries,
    warm_cad_splits,
)
from bench.eval.methods import Pose
from bench.eval.runner import placed_chamfer
from bench.eval.tables import FULL, PARTIAL, RRE_DEG, TOP1, make_cases, score
from service.factories import get_extractors
from service.pipeline import Pipeline
from service.pointcloud.views import diagonal, partial_view, posed, random_pose, subsample
from service.settings import Settings


def cases_of(splits, seed: int, n_points: int, noise: float, draws: int):
    """(kind, case) of every query: its Table I full shape and its Table II partial view, each
    left to retrieval (cad_id None)."""
    out = []
    for i, split in enumerate(splits):
        cd = placed_chamfer(split)
        for case in make_cases(split, cd, seed, i, n_points, noise, draws):
            if case.table == "I":
                out.append((FULL, replace(case, cad_id=None, cad_role=TOP1)))
            elif case.cad_role == TOP1:
                out.append((PARTIAL, case))
    return out


def register(pipeline: Pipeline, case, category: str | None, seed: int):
    """Ours (symmetry + ICP, top_k=1) on the case: (chosen category, Pose)."""
    reg = pipeline.register(case.points, category, top_k=1, seed=seed, refine=True)
    r = reg.best.result
    others = tuple((h.rotation, h.translation) for h in r.other_poses)
    pose = Pose(reg.best.cad_id, r.found, r.rotation, r.translation, reg.timing_ms["total"], others)
    return reg.category, pose


def split_and_pipeline(data: Path | None, database: int, queries: int, seed: int):
    """corsair eval's split of `data` and ours (symmetry + ICP) on a fresh index of its
    database, each model's split and fields computed."""
    settings = Settings()
    splits = load(data, database, queries, seed)
    extractors = get_extractors(settings)
    index = fresh_index(splits, extractors, settings)
    pipeline, _ = pipelines(index, extractors, settings)
    warm_cad_splits(pipeline)
    return splits, pipeline


def run(data: Path | None, queries: int, database: int, draws: int, seed: int) -> dict:
    splits, pipeline = split_and_pipeline(data, database, queries, seed)
    cad_points = {(s.category, x.shape_id): x.xyz for s in splits for x in s.database}
    symmetries = shape_symmetries(splits)
    rows: dict[tuple[str, str], dict] = {}
    for kind, case in cases_of(splits, seed, 5_000, 0.005, draws):
        row = rows.setdefault((kind, case.category), {"n": 0, "right_category": 0})
        row["n"] += 1
        for mode, category in (("named", case.category), ("free", None)):
            chosen, pose = register(pipeline, case, category, seed)
            if chosen != case.category:
                rre = np.inf
            else:
                order, centre = metrics.either_symmetry(
                    symmetries[chosen, pose.cad_id], symmetries[chosen, case.query_id]
                )
                record = score(case, pose, cad_points[chosen, pose.cad_id], order, centre)
                rre = np.inf if record["rre_deg"] is None else record["rre_deg"]
            for t in RRE_DEG[:2]:
                key = f"{mode}_rre_le_{t:g}"
                row[key] = row.get(key, 0) + int(rre <= t)
            row.setdefault(f"{mode}_ms", []).append(pose.ms)
            if mode == "free":
                row["right_category"] += int(chosen == case.category)
    return {
        "config": {
            "data": str(data),
            "queries": queries,
            "database": database,
            "draws": draws,
            "seed": seed,
        },  # fmt: skip
        "rows": [
            {"kind": kind, "category": category, **summarise(row)}
            for (kind, category), row in sorted(rows.items())
        ],
    }


# Category scores compared by --database-loo: over the re-ranked hits' aligned Chamfer
# distances, best first (the service uses the mean of the first 3).
SCORES = {
    "nearest": lambda c: c[0],
    "mean of 3": lambda c: float(np.mean(c[:3])),
    "mean of 5": lambda c: float(np.mean(c[:5])),
    "median of 10": lambda c: float(np.median(c[:10])),
}


def database_loo(data: Path | None, database: int, seed: int) -> dict:
    """Per (kind, category), the % of database shapes whose category each of SCORES picks,
    the shape left out of its own category's search."""
    splits, pipeline = split_and_pipeline(data, database, 1, seed)
    ids = {s.category: [x.shape_id for x in s.database] for s in splits}
    right: dict[tuple[str, str], dict[str, int]] = {}
    for c_no, split in enumerate(splits):
        scale = float(np.median([diagonal(x.xyz) for x in split.database]))
        for i, shape in enumerate(split.database):
            for kind in (FULL, PARTIAL):
                rng = np.random.default_rng([seed, c_no, i, kind == FULL, 3])
                rot, trans = random_pose(rng, scale)
                if kind == FULL:
                    points = posed(subsample(shape.xyz, 5_000, rng), rot, trans)
                else:
                    points = posed(partial_view(shape.xyz, rng, 0.005, 5_000), rot, trans)
                chamfers = {
                    c: [
                        h.chamfer
                        for h in pipeline.retrieve(
                            points, c, k=10, candidates=[x for x in pool if x != shape.shape_id]
                        ).hits
                    ]
                    for c, pool in ids.items()
                }
                row = right.setdefault((kind, split.category), {"n": 0})
                row["n"] += 1
                for name, of in SCORES.items():
                    picked = min(chamfers, key=lambda c: of(chamfers[c]))
                    row[name] = row.get(name, 0) + int(picked == split.category)
    return {
        f"{kind}, {category}": {
            "n": row["n"],
            **{k: round(100 * row[k] / row["n"], 1) for k in SCORES},
        }
        for (kind, category), row in sorted(right.items())
    }


def summarise(row: dict) -> dict:
    n = row["n"]
    out = {"n": n, "right_category_pct": round(100 * row["right_category"] / n, 1)}
    for mode in ("named", "free"):
        for t in RRE_DEG[:2]:
            out[f"{mode}_rre_le_{t:g}_pct"] = round(100 * row[f"{mode}_rre_le_{t:g}"] / n, 1)
        out[f"{mode}_median_ms"] = round(float(np.median(row[f"{mode}_ms"])), 1)
    return out


def markdown(result: dict) -> str:
    lines = [
        "| cases | category | right category | RRE <= 5 / 15 deg, named | without a category "
        "| median ms, named / without |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['kind']} | {r['category']} ({r['n']}) | {r['right_category_pct']}% "
            f"| {r['named_rre_le_5_pct']} / {r['named_rre_le_15_pct']} "
            f"| {r['free_rre_le_5_pct']} / {r['free_rre_le_15_pct']} "
            f"| {r['named_median_ms']} / {r['free_median_ms']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.eval.category_free", description=__doc__)
    parser.add_argument(
        "--data", type=Path, default=None, help="default: ShapeNet PC15k if present"
    )
    parser.add_argument("--queries", type=int, default=20)
    parser.add_argument("--database", type=int, default=50)
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="also write the numbers here")
    parser.add_argument(
        "--database-loo", action="store_true", help="score categories on the database shapes"
    )
    args = parser.parse_args(argv)
    data = args.data if args.data is not None else default_data()
    if args.database_loo:
        loo = database_loo(data, args.database, args.seed)
        print("| cases | " + " | ".join(f"right by {k}" for k in SCORES) + " |")
        print("|---|" + "---:|" * len(SCORES))
        for name, row in loo.items():
            cells = " | ".join(f"{row[k]}%" for k in SCORES)
            print(f"| {name} ({row['n']}) | {cells} |")
        return
    result = run(data, args.queries, args.database, args.draws, args.seed)
    print(markdown(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
