"""`run`: load the split, build a fresh database index, run every method on the same cases,
and write the report. Everything is seeded; nothing is cached unless asked."""

import logging
import os
import platform
import time
from collections import Counter
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.eval import metrics, report
from bench.eval.d2 import D2_LABEL, D2Retrieval
from bench.eval.data import CategorySplit, symmetry_summary
from bench.eval.database import (
    fresh_or_cached_index,
    load,
    pipelines,
    shape_symmetries,
    warm_cad_splits,
)
from bench.eval.methods import METHODS, build_methods, features_label
from bench.eval.tables import (
    D2,
    FULL,
    OURS,
    PARTIAL,
    RRE_DEG,
    TOP1,
    make_cases,
    retrieval_record,
    score,
    summarise_registration,
    summarise_retrieval,
)
from service.factories import get_extractors
from service.geometry.rigid import UP
from service.pipeline import Pipeline
from service.settings import Settings

log = logging.getLogger("corsair.eval")


def machine() -> dict:
    import open3d

    return {
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "open3d": open3d.__version__,
        "load_average_at_start": [round(x, 2) for x in os.getloadavg()],
    }


def run(
    data: Path | None,
    out: Path,
    *,
    queries: int = 20,
    database: int = 50,
    draws: int = 1,
    seed: int = 0,
    methods: tuple[str, ...] = METHODS,
    settings: Settings | None = None,
    n_points: int = 5_000,
    noise: float = 0.005,
    open3d_iterations: int = 100_000,
    cache: bool = False,
    alignments: int = 4,
    progress: bool = True,
    gravity: bool = False,
    symmetry: str = "detected",
) -> dict:
    """Tables I-III on `data` (None: generated shapes); writes report.md, results.json and PNGs
    into out and returns the results. queries and database count shapes per category; each query
    is posed (and viewed) `draws` times. gravity: ours is given each query's true up direction
    (R* @ +y, as a robot's IMU would give it) and searches the yaw about it only. symmetry: how
    a real shape's rotations about up are known (data.load_folder), which the RRE forgives."""
    settings = settings or Settings()
    started, info = time.perf_counter(), machine()
    splits = load(data, database, queries, seed, symmetry)
    out.mkdir(parents=True, exist_ok=True)
    extractors = get_extractors(settings)
    index = fresh_or_cached_index(splits, extractors, settings, out, cache)
    with_sym, without_sym = pipelines(index, extractors, settings)
    warm_cad_splits(with_sym)
    warm_cad_splits(without_sym)
    shapes = {(s.category, x.shape_id): x for s in splits for x in s.database}
    cad_points = {key: x.xyz for key, x in shapes.items()}
    chosen = build_methods(
        tuple(methods), with_sym, without_sym, cad_points, open3d_iterations, seed
    )
    log.info("Chamfer-distance matrices ...")
    partners = {s.category: placed_chamfer(s) for s in splits}
    cases = [
        c
        for i, s in enumerate(splits)
        for c in make_cases(s, partners[s.category], seed, i, n_points, noise, draws)
    ]
    log.info("%d registration cases x %d methods ...", len(cases), len(chosen))
    d2 = D2Retrieval.build(splits)
    # The cases' partners come from the Chamfer of the shapes as placed; retrieval is scored
    # against the shapes' Chamfer at their centroids (docs/evaluation.md, Metrics).
    relevance = {s.category: chamfer_matrices(s) for s in splits}
    retrievals = retrieve_all(with_sym, d2, splits, cases, relevance)
    symmetries = shape_symmetries(splits)
    # The ICP reach in data units, per category: the truth's fit gets the answers' polish.
    icp_reach = {
        s.category: settings.refine.icp_distance_voxels
        * with_sym.extractor_for(s.category).voxel_size
        * with_sym.category(s.category).scale
        for s in splits
    }
    records, renders = register_all(
        chosen, cases, cad_points, symmetries, alignments, progress, icp_reach, gravity
    )
    options = dict(queries=queries, database=database, draws=draws, seed=seed, points=n_points,
                   noise=noise, open3d_iterations=open3d_iterations, gravity=gravity,
                   symmetry=symmetry if data is not None else "exact")  # fmt: skip
    result = {
        "config": describe(data, options, chosen, with_sym, splits, settings, d2),
        "machine": {**info, "load_average_at_end": [round(x, 2) for x in os.getloadavg()]},
        "table1": summarise_registration(records, "I"),
        "table2": summarise_registration(records, "II"),
        "table3": summarise_retrieval(retrievals, relevance),
        "records": records,
        "retrievals": retrievals,
        "wall_s": round(time.perf_counter() - started, 1),
    }
    report.write(out, result, renders, cad_points)
    return result


def describe(
    data, options: dict, methods, pipeline: Pipeline, splits, settings: Settings, d2: D2Retrieval
) -> dict:
    """The run's configuration, as recorded in results.json and the report."""
    features = features_label(pipeline, [s.category for s in splits])
    reranked = ", re-ranked" if pipeline.retriever.reranker.enabled else ""
    return {
        "data": str(data) if data else "generated (model/shapes)",
        **options,
        "methods": [m.key for m in methods],
        "labels": {m.key: m.label for m in methods},
        "features": features,
        # Table III's methods
        "retrieval_labels": {OURS: f"ours ({features}{reranked})", D2: D2_LABEL},
        "d2": d2.describe(),
        "extractors": {s.category: pipeline.extractor_for(s.category).describe() for s in splits},
        "symmetry": {s.category: symmetry_summary(s) for s in splits},
        # How many shapes have each rotation order (1 none, 2, 4, 0 round).
        "rotation_orders": {
            s.category: {
                part: dict(sorted(Counter(str(x.rotation_order) for x in shapes).items()))
                for part, shapes in (("database", s.database), ("queries", s.queries))
            }
            for s in splits
        },
        "settings": settings.model_dump(mode="json", exclude={"api_key"}),
    }


def placed_chamfer(split: CategorySplit) -> np.ndarray:
    """(queries x database) Chamfer distances of the shapes as their files place them: what
    make_cases draws each case's partner by."""
    return metrics.chamfer_matrix([q.xyz for q in split.queries], [d.xyz for d in split.database])


def chamfer_matrices(split: CategorySplit) -> tuple[np.ndarray, np.ndarray]:
    """(queries x database) and (database x database) Chamfer distances of the shapes at their
    centroids: retrieval's relevance (metrics.chamfer_matrix)."""
    db, queries = [d.xyz for d in split.database], [q.xyz for q in split.queries]
    return (
        metrics.chamfer_matrix(queries, db, centred=True),
        metrics.chamfer_matrix(db, db, centred=True),
    )


def retrieve_all(pipeline: Pipeline, d2: D2Retrieval, splits, cases, cds) -> list[dict]:
    """Table III: the top-M of the full posed shape (Table I's query) and of the partial view,
    by ours (the served retrieval) and by D2, on the same points and the same database."""
    by_split = {s.category: s for s in splits}
    records = []
    for case in cases:
        if case.table == "II" and case.cad_role != TOP1:
            continue  # one retrieval per partial view
        split = by_split[case.category]
        q = [x.shape_id for x in split.queries].index(case.query_id)
        m = metrics.m_of(len(split.database))
        start = time.perf_counter()
        hits = pipeline.retrieve(case.points, case.category, k=m).hits
        ms = 1000 * (time.perf_counter() - start)
        kind, (cd, cd_db) = FULL if case.table == "I" else PARTIAL, cds[case.category]
        ids = [h.cad_id for h in hits]
        records.append(retrieval_record(split, q, kind, ids, cd, cd_db, ms, OURS))
        d2_ids, d2_ms = d2.retrieve(case.points, case.category, k=m)
        records.append(retrieval_record(split, q, kind, d2_ids, cd, cd_db, d2_ms, D2))
    return records


def register_all(
    methods,
    cases,
    cad_points,
    symmetries,
    n_renders: int,
    progress: bool,
    icp_reach: dict[str, float],
    gravity: bool = False,
):
    """Every method on every case, interleaved (so load changes hit all methods alike); the
    first method calls are a warm-up. Returns the records and a few Table II top-1 cases with
    every method's pose and RRE, for the alignment pictures. gravity: pass each case's true up
    direction (R* @ +y) to the methods (Open3D ignores it). icp_reach: per category, the ICP
    distance (data units) with which a wrong pose's `scd_truth` is measured."""
    for m in methods:  # warm-up: lazy imports, first allocations; not recorded
        m.solve(cases[0].points, cases[0].category, cases[0].cad_id, _up(cases[0], gravity))
    records, renders = [], []
    picks = _render_picks(cases, n_renders)
    for i, case in enumerate(tqdm(cases, desc="registering", disable=not progress)):
        poses, errors = {}, {}
        for m in methods:
            pose = m.solve(case.points, case.category, case.cad_id, _up(case, gravity))
            key = (case.category, pose.cad_id)
            model_sym, query_sym = symmetries[key], symmetries[(case.category, case.query_id)]
            order, centre = metrics.either_symmetry(model_sym, query_sym)
            record = score(case, pose, cad_points[key], order, centre)
            record.update(model_rotation_order=model_sym[0], query_rotation_order=query_sym[0])
            record["scd_truth"] = truth_fit(
                case, pose, record, cad_points[key], order, centre, icp_reach[case.category]
            )
            records.append({**record, "method": m.key})
            poses[m.key], errors[m.key] = pose, records[-1]["rre_deg"]
        if i in picks:
            renders.append((case, poses, errors))
    return records, renders


def truth_fit(case, pose, record, cad_xyz, order, centre, reach: float) -> float | None:
    """For a wrong pose (RRE beyond 15 degrees), the SCD of the true pose nearest it after the
    same ICP polish (metrics.scd_after_icp): above the answer's SCD, the answer fits this model
    better than the truth does, and no search over poses could have found the truth by its
    SCD. None for right poses and failures."""
    if not record["found"] or record["rre_deg"] is None or record["rre_deg"] <= RRE_DEG[1]:
        return None
    rot, trans = metrics.nearest_symmetric_pose(
        pose.rotation, case.rotation, case.translation, order, centre
    )
    return round(metrics.scd_after_icp(case.points, cad_xyz, rot, trans, reach), 6)


def _up(case, gravity: bool):
    """The canonical up axis (+y) in the case's query frame, or None."""
    return case.rotation @ UP if gravity else None


def _render_picks(cases, n: int) -> set[int]:
    """Indices of the first n Table II top-1 cases, alternating between categories."""
    by_cat: dict[str, list[int]] = {}
    for i, c in enumerate(cases):
        if c.table == "II" and c.cad_role == TOP1:
            by_cat.setdefault(c.category, []).append(i)
    order = [i for group in zip(*by_cat.values(), strict=False) for i in group] if by_cat else []
    return set(order[:n])
