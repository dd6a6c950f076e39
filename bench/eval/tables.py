"""The protocol of each table: which queries, which CAD model, and the numbers summarised.

Table I (paper Table I): a held-out full shape under a random SO(3) pose, registered with a random
one of its P_G (the 10% of the database nearest by Chamfer distance). Table II (paper Table II):
a partial noisy view under a random SO(3) pose, registered with the ground-truth most similar
model (lowest Chamfer distance) and with the top-1 retrieved one. Table III (paper Table III):
retrieval of the full posed shape and of the partial view: Precision@M and top-1 Chamfer distance,
by our global feature and by the classical D2 shape distribution (bench/eval/d2.py).
"""

from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from bench.eval import metrics
from bench.eval.data import CategorySplit
from service.pointcloud.views import diagonal, partial_view, posed, random_pose, subsample

RRE_DEG = (5.0, 15.0, 45.0)
RTE = {"I": (0.03, 0.05, 0.10), "II": (0.05, 0.10, 0.15)}  # the paper's, data units
UP_WRONG_DEG, UPSIDE_DOWN_DEG = 15.0, 150.0  # failure modes: the up axis off by more than these
RANDOM_POSITIVE, GT_SIMILAR, TOP1 = "random of P_G", "GT most similar", "top-1 retrieved"
FULL, PARTIAL = "full shape, random pose", "partial noisy view, random pose"
OURS, D2 = "ours", "d2"  # the retrieval methods of Table III: our global feature, D2


@dataclass(frozen=True, eq=False)
class Case:
    """One registration problem: ``points ≈ rotation @ canonical query + translation``."""

    table: str  # "I" or "II"
    category: str
    query_id: str
    draw: int  # which of the query's random poses (and views)
    points: np.ndarray  # (N, 3) float32, the posed query
    rotation: np.ndarray  # R*
    translation: np.ndarray  # p*, data units
    cad_role: str
    cad_id: str | None  # fixed by the protocol; None: whatever retrieval returns first


def make_cases(
    split: CategorySplit,
    cd: np.ndarray,
    seed: int,
    cat_no: int,
    n_points: int,
    noise: float,
    draws: int = 1,
) -> list[Case]:
    """Table I and Table II cases of every query of one category, `draws` random poses (and
    views) each; cd is (queries, database). Every (query, draw, table) has its own seeded
    stream, so a case does not depend on the others, nor on how many there are."""
    m, ids = metrics.m_of(len(split.database)), [s.shape_id for s in split.database]
    scale = float(np.median([diagonal(s.xyz) for s in split.database]))
    cases = []
    for q, shape in enumerate(split.queries):
        for d in range(draws):
            # Table I: the full shape, posed, against a random one of its 10% most similar.
            rng = np.random.default_rng([seed, cat_no, q, d, 1])
            partner = ids[int(rng.choice(metrics.positive_set(cd[q], m)))]
            rot, trans = random_pose(rng, scale)
            full = posed(subsample(shape.xyz, n_points, rng), rot, trans)
            case = Case(
                "I", shape.category, shape.shape_id, d, full, rot, trans, RANDOM_POSITIVE, partner
            )
            cases.append(case)
            # Table II: a partial noisy view, posed, against the GT most similar and the top-1.
            rng = np.random.default_rng([seed, cat_no, q, d, 2])
            view = partial_view(shape.xyz, rng, noise, n_points)
            rot, trans = random_pose(rng, scale)
            points, gt = posed(view, rot, trans), ids[int(np.argmin(cd[q]))]
            for role, cad_id in ((GT_SIMILAR, gt), (TOP1, None)):
                case = Case(
                    "II", shape.category, shape.shape_id, d, points, rot, trans, role, cad_id
                )
                cases.append(case)
    return cases


def score(
    case: Case, pose, cad_xyz: np.ndarray, rotation_order: int, centre: np.ndarray | None = None
) -> dict:
    """The record of one method on one case: errors, SCD and time (failures: None errors).
    Both errors are against the equally correct pose nearest the estimate (the CAD model's
    rotations about its vertical axis through `centre`, default the origin)."""
    centre = np.zeros(3) if centre is None else np.asarray(centre, np.float64)
    rre_sym = rte_sym = np.inf
    if np.all(np.isfinite(pose.rotation)) and np.all(np.isfinite(pose.translation)):
        rot, trans = metrics.nearest_symmetric_pose(
            pose.rotation, case.rotation, case.translation, rotation_order, centre
        )
        rre_sym, rte_sym = metrics.rre(pose.rotation, rot), metrics.rte(pose.translation, trans)
    # The best of the other poses a caller also gets (`other_poses`; ours only).
    other_rre = min(
        (metrics.rre_symmetric(rot, case.rotation, rotation_order) for rot, _ in pose.others),
        default=np.inf,
    )
    values = {
        "rre_deg": rre_sym,
        "rre_other_poses_deg": other_rre,
        "rre_plain_deg": metrics.rre(pose.rotation, case.rotation),
        "up_error_deg": metrics.up_error(pose.rotation, case.rotation),
        "rte": rte_sym,
        "rte_plain": metrics.rte(pose.translation, case.translation),
        "scd": metrics.scd(case.points, cad_xyz, pose.rotation, pose.translation),
    }
    return {
        "table": case.table,
        "category": case.category,
        "query": case.query_id,
        "draw": case.draw,
        "cad_role": case.cad_role,
        "cad_id": pose.cad_id,
        "found": bool(pose.found),
        "rotation_order": rotation_order,
        "ms": round(pose.ms, 2),
        **{k: (round(v, 6) if np.isfinite(v) else None) for k, v in values.items()},
    }


def _finite(value: float) -> float | None:
    return value if np.isfinite(value) else None  # JSON has no infinity


def _inf(values):
    return [np.inf if v is None else v for v in values]


def summarise_registration(records: list[dict], table: str) -> list[dict]:
    """One row per (category, CAD role, method): % below each RRE/RTE threshold, median RRE,
    mean SCD over found poses, failures, median ms."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        if r["table"] == table:
            groups[r["category"], r["cad_role"], r["method"]].append(r)
    rows = []
    for (category, role, method), rs in groups.items():
        rre, rte = _inf([r["rre_deg"] for r in rs]), _inf([r["rte"] for r in rs])
        scds = [r["scd"] for r in rs if r["scd"] is not None and r["found"]]
        rows.append(
            {
                "category": category,
                "cad_role": role,
                "method": method,
                "n": len(rs),
                "failed": sum(not r["found"] for r in rs),
                "rre_pct": dict(
                    zip(map(str, RRE_DEG), metrics.percent_below(rre, RRE_DEG), strict=True)
                ),
                "rte_pct": dict(
                    zip(map(str, RTE[table]), metrics.percent_below(rte, RTE[table]), strict=True)
                ),
                "median_rre_deg": _finite(float(np.median(rre))),
                "failure_modes": failure_modes(rs),
                "mean_scd": float(np.mean(scds)) if scds else None,
                "median_ms": float(np.median([r["ms"] for r in rs])),
            }
        )
    return rows


def failure_modes(records: list[dict], threshold_deg: float = RRE_DEG[1]) -> dict | None:
    """How the poses beyond `threshold_deg` of RRE are wrong: no pose found; the CAD model's up
    axis off by more than UP_WRONG_DEG (`tilted`; `upside_down` beyond UPSIDE_DOWN_DEG, a subset
    of it); or upright but turned about up (`turned`). Across those, `truth_fits_worse` counts
    the wrong poses whose true pose, ICP-polished, has the higher SCD (runner.truth_fit), and
    `right_among_other_poses` those with a right pose among the other poses returned with
    them. None for records without the up error (a results.json from before it)."""
    if any("up_error_deg" not in r for r in records):
        return None
    wrong = [r for r in records if r["rre_deg"] is None or r["rre_deg"] > threshold_deg]
    up = [r["up_error_deg"] for r in wrong if r["found"] and r["up_error_deg"] is not None]
    return {
        "threshold_deg": threshold_deg,
        "wrong": len(wrong),
        "not_found": sum(not r["found"] or r["up_error_deg"] is None for r in wrong),
        "tilted": sum(u > UP_WRONG_DEG for u in up),
        "upside_down": sum(u > UPSIDE_DOWN_DEG for u in up),
        "turned": sum(u <= UP_WRONG_DEG for u in up),
        # One of the other poses returned with the answer is right (ours).
        "right_among_other_poses": sum(
            r.get("rre_other_poses_deg") is not None and r["rre_other_poses_deg"] <= threshold_deg
            for r in wrong
        ),
        # The truth, polished like an answer, fits the model worse than the answer does.
        "truth_fits_worse": sum(
            r.get("scd_truth") is not None and r["scd"] is not None and r["scd_truth"] > r["scd"]
            for r in wrong
        ),
    }


def retrieval_record(
    split: CategorySplit,
    q: int,
    kind: str,
    hits,
    cd: np.ndarray,
    cd_db: np.ndarray,
    ms: float,
    method: str = OURS,
) -> dict:
    """Precision@M and top-1 CD of one retrieval by `method` (OURS or D2); hits are cad_ids,
    nearest first."""
    ids = [s.shape_id for s in split.database]
    ranked = [ids.index(h) for h in hits]
    m = metrics.m_of(len(ids))
    return {
        "category": split.category,
        "query": split.queries[q].shape_id,
        "kind": kind,
        "method": method,
        "retrieved": list(hits),
        "gt_most_similar": ids[int(np.argmin(cd[q]))],
        "precision_at_m": metrics.precision_at_m(ranked, cd[q], m),
        "top1_cd": metrics.top1_cd(ranked[0], cd[q], cd_db),
        "ms": round(ms, 2),
    }


def summarise_retrieval(records: list[dict], cds: dict[str, tuple]) -> list[dict]:
    """One row per (category, query kind, retrieval method), each with the chance level of
    random retrieval: Precision@M = M/|Y| x 100 and the mean CD of a random database model to
    the GT one. Records without a method (older results.json) are ours."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        groups[r["category"], r["kind"], r.get("method", OURS)].append(r)
    rows = []
    for (category, kind, method), rs in groups.items():
        cd, cd_db = cds[category]
        chance_cd = float(np.mean([cd_db[:, int(np.argmin(row))].mean() for row in cd]))
        rows.append(
            {
                "category": category,
                "kind": kind,
                "method": method,
                "n": len(rs),
                "m": metrics.m_of(len(cd_db)),
                "precision_at_m_pct": 100 * float(np.mean([r["precision_at_m"] for r in rs])),
                "top1_cd": float(np.mean([r["top1_cd"] for r in rs])),
                "top1_is_gt_pct": 100
                * float(np.mean([r["retrieved"][0] == r["gt_most_similar"] for r in rs])),
                "chance_precision_at_m_pct": 100 * metrics.m_of(len(cd_db)) / len(cd_db),
                "chance_top1_cd": chance_cd,
                "median_ms": float(np.median([r["ms"] for r in rs])),
            }
        )
    return rows
