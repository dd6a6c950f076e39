"""Table III for a learned descriptor head (model/embedding/) on the eval's exact protocol.

Per category: the frozen shipped encoder's pooled features of views of the 50 database shapes
(cached), a head fitted on the database's Chamfer matrix (never on a query), saved under
.cache/embedding/; then the eval's held-out queries (bench/eval/tables.make_cases: the Table I
full shape and the Table II partial view, each posed, `draws` per query and seed) retrieved by

- `new`: the head's embedding, L2 nearest neighbours;
- `new+rerank`: its 20 nearest re-ranked by the served aligned Chamfer re-ranking (rerank.py);
- `fused`: the head's distance and the served descriptor's, each over its median, summed
  (fused+rerank: its 20 nearest re-ranked);
- `served`: the served `Pipeline.retrieve` (shape distribution, re-ranked);
- `served-desc`: the served descriptor alone, not re-ranked;
- `d2`: the D2 baseline of Table III (d2.py);

scored by Precision@M (M = 5 of 50) against the queries' Chamfer distances, as `corsair eval`.
`--holdout K` first fits on the database's first 50 - K shapes and scores views of the last K
against them (a validation that never touches the queries).

    python -m bench.eval.retrieval_head --seeds 0 1 --draws 3
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from bench.eval import metrics
from bench.eval.d2 import D2Retrieval
from bench.eval.data import default_data, load_folder
from bench.eval.database import fresh_index, warm_cad_splits
from bench.eval.tables import TOP1, make_cases
from model.embedding.fit import FitConfig, fit
from model.embedding.frozen import SHIPPED, FrozenEncoder
from model.embedding.head import save_head
from model.embedding.views import CACHE, ViewFeatures, cached_view_features
from service.factories import get_engine, get_extractors
from service.pipeline import Pipeline
from service.retrieval.search import model_features
from service.settings import Settings

log = logging.getLogger("corsair.embedding")
METHODS = ("new", "new+rerank", "fused", "fused+rerank", "served", "served-desc", "d2")
KINDS = ("full", "partial")


def category_data(
    split, cat_no: int, full: int, partial: int, cache: Path = CACHE, fine_d2: bool = False,
    hand_only: bool = False,
):  # fmt: skip
    """The frozen encoder, the database's view features and its Chamfer matrices; hand_only:
    without the encoder's columns (FrozenEncoder.hand_made), cut from the same cached views."""
    encoder = FrozenEncoder.shipped(split.category, fine_d2)
    db = [x.xyz for x in split.database]
    key = {"ids": [x.shape_id for x in split.database], "encoder": SHIPPED[split.category]}
    if fine_d2:
        key["features"] = encoder.version
    views = cached_view_features(encoder, key, db, cat_no, full, partial, cache)
    cd_db, cd_q = chamfer_matrices(split, cache)
    if hand_only:
        cut = np.ascontiguousarray(views.features[..., encoder.shape_slice])
        encoder, views = encoder.hand_made(), replace(views, features=cut)
    return encoder, views, cd_db, cd_q


def chamfer_matrices(
    split, cache: Path = CACHE, centred: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """(database x database) and (queries x database) Chamfer distances, cached by the ids;
    centred (retrieval's relevance, metrics.chamfer_matrix) or as placed (the eval's cases)."""
    ids = [x.shape_id for x in split.database + split.queries]
    tag = "centred" if centred else "placed"
    path = cache / f"chamfer-{tag}-{split.category}-{len(split.database)}-{len(split.queries)}.npz"
    if path.is_file() and np.load(path)["ids"].tolist() == ids:
        stored = np.load(path)
        return stored["cd_db"], stored["cd_q"]
    db = [x.xyz for x in split.database]
    cd_db = metrics.chamfer_matrix(db, db, centred=centred)
    cd_q = metrics.chamfer_matrix([q.xyz for q in split.queries], db, centred=centred)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, ids=np.array(ids), cd_db=cd_db, cd_q=cd_q)
    return cd_db, cd_q


def holdout_score(
    views: ViewFeatures, cd: np.ndarray, k: int, config: FitConfig, shape_dim: int
) -> dict:
    """Fit on the first S - k shapes; P@M (%) of the views of the last k against them."""
    s = len(cd) - k
    train = replace(views, features=views.features[:s])
    head, _ = fit(train, cd[:s, :s], config=config, shape_dim=shape_dim)
    catalog = head.embed(views.features[:s, 0])
    m = metrics.m_of(s)
    out = {}
    for kind, sl in (("full", slice(1, 1 + views.full)), ("partial", views.partial_views)):
        scores = []
        for i in range(s, len(cd)):
            e = head.embed(views.features[i, sl])
            for row in e:
                ranked = np.argsort(np.linalg.norm(catalog - row, axis=1), kind="stable")
                scores.append(metrics.precision_at_m(ranked, cd[i, :s], m))
        out[kind] = round(100 * float(np.mean(scores)), 1)
    return out


def rank_new(head, encoder, points, scale, catalog):
    e = head.embed(encoder.features(points / scale))[0]
    dist = np.linalg.norm(catalog - e, axis=1)
    return np.argsort(dist, kind="stable"), dist


def score_queries(split, cat_no, seeds, draws, head, encoder, catalog, cd_q, pipeline, d2):
    """{(seed, kind, method): [P@M per query]} on the eval's cases of one category."""
    cat = pipeline.category(split.category)
    ids = [x.shape_id for x in split.database]
    m, pool = metrics.m_of(len(ids)), pipeline.retriever.reranker.params.pool
    sd_catalog = np.stack([cat.get(i).global_ for i in ids])  # the served descriptors
    out: dict = {}
    placed_q = chamfer_matrices(split, centred=False)[1]  # the eval's cases, as it draws them
    for seed in seeds:
        cases = make_cases(split, placed_q, seed, cat_no, 5_000, 0.005, draws)
        for case in (c for c in cases if c.table == "I" or c.cad_role == TOP1):
            kind = "partial" if case.table == "II" else "full"
            row = cd_q[[x.shape_id for x in split.queries].index(case.query_id)]
            order, dist = rank_new(head, encoder, case.points, cat.scale, catalog)
            query = pipeline.encode(case.points, split.category, cat.scale)
            desc_dist = np.linalg.norm(sd_catalog - query.global_, axis=1)
            fused = dist / np.median(dist) + desc_dist / np.median(desc_dist)
            fused_order = np.argsort(fused, kind="stable")
            reranked = {}
            for name, o, d in (("new", order, dist), ("fused", fused_order, fused)):
                short = o[:pool]
                models = [model_features(cat.get(ids[i])) for i in short]
                rr, _ = pipeline.retriever.reranker.rerank(query, models, d[short])
                reranked[name] = short[rr]
            served = [h.cad_id for h in pipeline.retrieve(case.points, split.category, k=m).hits]
            desc = [i for i, _ in cat.search(query.global_, m)]
            d2_ids, _ = d2.retrieve(case.points, split.category, k=m)
            ranked = {
                "new": order, "new+rerank": reranked["new"],
                "fused": fused_order, "fused+rerank": reranked["fused"],
                "served": [ids.index(i) for i in served],
                "served-desc": [ids.index(i) for i in desc],
                "d2": [ids.index(i) for i in d2_ids],
            }  # fmt: skip
            for method, r in ranked.items():
                p = metrics.precision_at_m(list(r), row, m)
                out.setdefault(f"{seed}|{kind}|{method}", []).append(p)
    return out


def foreign_catalog(split, cat_no, seeds, draws, head, encoder, scale, cd_q) -> dict:
    """A catalog the head never saw: the 20 query shapes (canonical, whole) are the catalog, and
    each one's eval cases (full and partial, posed) retrieve among the other 19, M = 2, against
    their Chamfer matrix (the cases are the eval's: cd_q, queries x database, picks their
    partners as in the eval). By the head, the served descriptor alone (the shape distribution of
    the voxel means, L2), the two fused as in score_queries, and D2 (its bins on these shapes).
    Returns {f"{seed}|{kind}|{method}": P@M %}."""
    shapes = [q.xyz for q in split.queries]
    cd = metrics.chamfer_matrix(shapes, shapes, centred=True)
    placed_q = chamfer_matrices(split, centred=False)[1]
    feats = np.stack([encoder.features(x / scale) for x in shapes])
    catalog = {"new": head.embed(feats), "served-desc": feats[:, encoder.served_slice]}
    d2 = D2Retrieval.build([replace(split, database=split.queries)]).categories[split.category]
    m, ids, out = metrics.m_of(len(shapes) - 1), [q.shape_id for q in split.queries], {}
    for seed in seeds:
        for case in make_cases(split, placed_q, seed, cat_no, 5_000, 0.005, draws):
            if case.table == "II" and case.cad_role != TOP1:
                continue
            kind, q = ("partial" if case.table == "II" else "full"), ids.index(case.query_id)
            f = encoder.features(case.points / scale)
            query = {"new": head.embed(f)[0], "served-desc": f[encoder.served_slice]}
            dist = {k: np.linalg.norm(catalog[k] - query[k], axis=1) for k in catalog}
            ranked = {k: np.argsort(d, kind="stable") for k, d in dist.items()}
            fused = sum(d / np.median(d) for d in dist.values())
            ranked["fused"] = np.argsort(fused, kind="stable")
            ranked["d2"] = np.array([ids.index(i) for i in d2.rank(case.points)])
            for method, r in ranked.items():
                r = [i for i in r if i != q]
                p = metrics.precision_at_m(r, np.delete(cd[q], q), m)
                out.setdefault(f"{seed}|{kind}|{method}", []).append(p)
    return {k: round(100 * float(np.mean(v)), 1) for k, v in out.items()}


def run(
    data: Path, seeds, draws: int, full: int, partial: int, holdout: int, config: FitConfig,
    fine_d2: bool = False, foreign: bool = False, hand_only: bool = False,
):  # fmt: skip
    torch.set_num_threads(2)
    splits = load_folder(data, 50, 20, "assumed")  # symmetry plays no part in retrieval
    settings = Settings()
    extractors = get_extractors(settings)
    index = fresh_index(splits, extractors, settings)
    pipeline = Pipeline(index, extractors, get_engine(settings), settings)
    warm_cad_splits(pipeline)
    d2 = D2Retrieval.build(splits)
    result: dict = {"fit": asdict(config), "views": {"full": full, "partial": partial},
                    "draws": draws, "seeds": list(seeds), "categories": {}}  # fmt: skip
    for cat_no, split in enumerate(splits):
        log.info("%s: views and Chamfer matrices ...", split.category)
        encoder, views, cd_db, cd_q = category_data(
            split, cat_no, full, partial, fine_d2=fine_d2, hand_only=hand_only
        )
        entry: dict = {"features": encoder.version}
        if holdout:
            entry["holdout"] = holdout_score(views, cd_db, holdout, config, encoder.shape_dim)
            log.info("%s holdout P@M %s", split.category, entry["holdout"])
        head, history = fit(views, cd_db, config=config, shape_dim=encoder.shape_dim)
        save_head(CACHE / f"{split.category}-head.pt", head, {"fit": asdict(config)})
        catalog = head.embed(views.features[:, 0])
        scores = score_queries(
            split, cat_no, seeds, draws, head, encoder, catalog, cd_q, pipeline, d2
        )
        if foreign:
            scale = pipeline.category(split.category).scale
            entry["foreign"] = foreign_catalog(
                split, cat_no, seeds, draws, head, encoder, scale, cd_q
            )
            log.info("%s foreign catalog P@M %s", split.category, entry["foreign"])
        entry["loss"] = [round(history[0], 4), round(history[-1], 4)]
        entry["precision_at_m_pct"] = {k: round(100 * float(np.mean(v)), 1)
                                       for k, v in scores.items()}  # fmt: skip
        entry["queries"] = {k: len(v) for k, v in scores.items()}
        result["categories"][split.category] = entry
    return result


def markdown(result: dict) -> str:
    lines = ["| seed | category | query | " + " | ".join(METHODS) + " |",
             "|---|---|---|" + "---:|" * len(METHODS)]  # fmt: skip
    for seed in result["seeds"]:
        for category, entry in result["categories"].items():
            p = entry["precision_at_m_pct"]
            for kind in KINDS:
                cells = " | ".join(str(p[f"{seed}|{kind}|{m}"]) for m in METHODS)
                lines.append(f"| {seed} | {category} | {kind} | {cells} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=default_data())
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument("--full", type=int, default=12, help="full views per database shape")
    parser.add_argument("--partial", type=int, default=12, help="partial views per shape")
    parser.add_argument("--holdout", type=int, default=0, help="validate on the last K first")
    parser.add_argument("--steps", type=int, default=FitConfig.steps)
    parser.add_argument("--self-mass", type=float, default=FitConfig.self_mass)
    parser.add_argument(
        "--fine-d2", action="store_true", help="add a 64-bin D2 to the head's input"
    )
    parser.add_argument(
        "--foreign", action="store_true", help="also score a catalog of the unseen query shapes"
    )
    parser.add_argument(
        "--hand-only", action="store_true", help="ablation: the head without the encoder"
    )
    parser.add_argument("--out", type=Path, default=CACHE / "retrieval_head.json")
    args = parser.parse_args(argv)
    if args.data is None:
        parser.error("needs the ShapeNet data (--data); generated shapes have no shipped encoder")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    config = FitConfig(steps=args.steps, self_mass=args.self_mass)
    result = run(args.data, args.seeds, args.draws, args.full, args.partial, args.holdout, config,
                 args.fine_d2, args.foreign, args.hand_only)  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(markdown(result))


if __name__ == "__main__":
    main()
