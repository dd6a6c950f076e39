"""Leave-one-out retrieval on the eval's database shapes: where retrieval settings are chosen.

`corsair eval` keeps its query shapes for the report; settings tuned on them would flatter it.
This study never touches them: each database shape in turn is the query (posed; and as a partial
noisy view, posed), the other database shapes are the database (the request's `candidates`),
and Precision@M is scored against the Chamfer distances between database shapes, M = 10% of
the others. Every variant runs the served `Pipeline.retrieve` on the same points, and the D2
baseline (d2.py) ranks them too, its histograms built on the database shapes.

    python -m bench.eval.loo --variant rerank_pool=0 --variant rerank_descriptor_weight=0.5
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from bench.eval import metrics
from bench.eval.d2 import D2Retrieval
from bench.eval.data import default_data
from bench.eval.database import build_index, load, warm_cad_splits
from service.factories import get_engine, get_extractors
from service.geometry.rigid import UP
from service.pipeline import Pipeline
from service.pointcloud.views import diagonal, partial_view, posed, random_pose, subsample
from service.settings import Settings

KINDS = ("full shape, random pose", "partial noisy view, random pose")


def views(split, seed: int, cat_no: int, draws: int, n_points: int, noise: float):
    """[(database row, kind, points, up)]: each database shape posed, and viewed then posed;
    up is the shape's +y in the query frame (the gravity a robot would know)."""
    scale = float(np.median([diagonal(s.xyz) for s in split.database]))
    out = []
    for i, shape in enumerate(split.database):
        for d in range(draws):
            rng = np.random.default_rng([seed, cat_no, i, d, 3])
            rot, trans = random_pose(rng, scale)
            full = posed(subsample(shape.xyz, n_points, rng), rot, trans)
            out.append((i, KINDS[0], full, rot @ UP))
            view = partial_view(shape.xyz, rng, noise, n_points)
            rot, trans = random_pose(rng, scale)
            out.append((i, KINDS[1], posed(view, rot, trans), rot @ UP))
    return out


def with_retrieval(settings: Settings, **changes) -> Settings:
    return settings.model_copy(update={"retrieval": settings.retrieval.model_copy(update=changes)})


def study(
    data: Path | None,
    variants: list[dict],
    *,
    database: int = 50,
    draws: int = 3,
    seed: int = 0,
    n_points: int = 5_000,
    noise: float = 0.005,
    settings: Settings | None = None,
    gravity: bool = False,
) -> dict:
    """Precision@M (%) of every variant (changes to the retrieval settings), per category and
    kind of query, and the median milliseconds per retrieval. gravity: each retrieval is given
    the query's true up direction (D2 does not use it)."""
    settings = settings or Settings()
    splits = load(data, database, 1, seed)  # one query shape per category, never used
    extractors = get_extractors(settings)
    with tempfile.TemporaryDirectory(prefix="corsair-loo-") as tmp:
        index = build_index(splits, extractors, settings, Path(tmp))
    shapes = {s.category: [x.xyz for x in s.database] for s in splits}
    cds = {c: metrics.chamfer_matrix(xyz, xyz, centred=True) for c, xyz in shapes.items()}
    queries = {
        s.category: views(s, seed, cat_no, draws, n_points, noise)
        for cat_no, s in enumerate(splits)
    }
    d2 = D2Retrieval.build(splits)
    rows = []
    for split in splits:
        ids, cd = [x.shape_id for x in split.database], cds[split.category]
        d2_scores: dict[str, list[float]] = {}
        m = metrics.m_of(len(ids) - 1)
        for i, kind, points, _ in queries[split.category]:
            ranked = [ids.index(j) for j in d2.categories[split.category].rank(points)]
            ranked.remove(i)
            d2_scores.setdefault(kind, []).append(
                metrics.precision_at_m(ranked, np.delete(cd[i], i), m)
            )
        rows += [_row("D2", split.category, kind, d2_scores[kind], []) for kind in KINDS]
    for changes in variants:
        s = with_retrieval(settings, **changes)
        pipeline = Pipeline(index, extractors, get_engine(s), s)
        warm_cad_splits(pipeline)
        for split in splits:
            ids, cd = [x.shape_id for x in split.database], cds[split.category]
            m = metrics.m_of(len(ids) - 1)
            scores: dict[str, list[float]] = {k: [] for k in KINDS}
            times = []
            for i, kind, points, up in queries[split.category]:
                others = ids[:i] + ids[i + 1 :]
                up = up if gravity else None
                out = pipeline.retrieve(points, split.category, k=m, candidates=others, up=up)
                times.append(out.timing_ms["total"])
                row = np.delete(cd[i], i)
                ranked = [others.index(h.cad_id) for h in out.hits]
                scores[kind].append(metrics.precision_at_m(ranked, row, m))
            rows += [_row(changes, split.category, kind, scores[kind], times) for kind in KINDS]
    return {
        "database": database, "draws": draws, "seed": seed, "points": n_points, "noise": noise,
        "data": str(data) if data else "generated (model/shapes)", "gravity": gravity,
        "rows": rows,
    }  # fmt: skip


def _row(variant, category: str, kind: str, scores: list[float], times: list[float]) -> dict:
    return {
        "variant": variant, "category": category, "query": kind,
        "precision_at_m_pct": round(100 * float(np.mean(scores)), 1), "queries": len(scores),
        "median_ms": round(float(np.median(times)), 1) if times else None,
    }  # fmt: skip


def markdown(result: dict) -> str:
    lines = [
        "| variant | category | query | P@M % | median ms |",
        "|---|---|---|---:|---:|",
    ]
    for r in result["rows"]:
        variant = r["variant"]
        if isinstance(variant, dict):  # else the D2 baseline
            variant = ", ".join(f"{k}={v}" for k, v in variant.items()) or "defaults"
        ms = "-" if r["median_ms"] is None else r["median_ms"]
        lines.append(
            f"| {variant} | {r['category']} | {r['query']} | {r['precision_at_m_pct']} | {ms} |"
        )
    return "\n".join(lines)


def _variant(text: str) -> dict:
    """'rerank_pool=0,rerank_points=128' -> {'rerank_pool': 0, 'rerank_points': 128}."""
    out = {}
    for part in filter(None, text.split(",")):
        key, _, value = part.partition("=")
        out[key.strip()] = json.loads(value)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=default_data())
    parser.add_argument("--database", type=int, default=50)
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--variant", action="append", type=_variant, default=None,
        help="retrieval settings to change, e.g. rerank_pool=0 (repeat; default: the settings)",
    )  # fmt: skip
    parser.add_argument(
        "--gravity", action="store_true", help="give each retrieval the query's true up"
    )
    parser.add_argument("--out", type=Path, default=Path(".cache/loo.json"))
    args = parser.parse_args(argv)
    result = study(args.data, args.variant or [{}], database=args.database, draws=args.draws,
                   seed=args.seed, gravity=args.gravity)  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(markdown(result))


if __name__ == "__main__":
    main()
