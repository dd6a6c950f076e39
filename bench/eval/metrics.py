"""The evaluation metrics of the paper (Sec. V-A), written out in docs/evaluation.md.

Rotations and translations follow ``query ≈ R @ cad + p``; angles are degrees, lengths are in the
data's units. A failed registration has a non-finite pose and counts as an infinite error.
"""

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from service.geometry.distance import ChamferScorer
from service.geometry.rigid import UP, rotation_error_deg
from service.registration.icp import icp_refine

CHAMFER_POINTS = 2_048  # points per shape for the Chamfer-distance matrix


def rre(rot_est: np.ndarray, rot_true: np.ndarray) -> float:
    """arccos((tr(R_est^T R*) - 1) / 2) in degrees; inf for a failed (non-finite) pose."""
    if not np.all(np.isfinite(rot_est)):
        return float("inf")
    return rotation_error_deg(rot_est, rot_true)


def up_error(rot_est: np.ndarray, rot_true: np.ndarray) -> float:
    """Angle in degrees between where the estimate and the truth put the CAD model's up axis
    (R @ +y) in the query frame: 0 for any pose that is only turned about up, 90 for a model
    lying on its side, 180 upside down. No symmetry about up changes it. inf when failed."""
    if not np.all(np.isfinite(rot_est)):
        return float("inf")
    cos = float(np.dot(rot_est @ UP, rot_true @ UP))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def rotations_about_up(order: int) -> list[np.ndarray]:
    """The `order` rotations about +y by multiples of 360/order degrees, identity first."""
    return rotations_about_up_by(2 * np.pi * np.arange(max(order, 1)) / max(order, 1))


def symmetry_centre(xyz: np.ndarray) -> np.ndarray:
    """The point (x, 0, z) the vertical symmetry axis of a shape passes through: its centroid's
    horizontal part (the centroid of a shape lies on every axis of its rotational symmetry)."""
    return np.asarray(xyz, np.float64).mean(axis=0) * np.array([1.0, 0.0, 1.0])


def either_symmetry(model: tuple[int, np.ndarray], query: tuple[int, np.ndarray]):
    """The turns that leave a registration's answer undecided, as (rotation_order, centre):
    the model's own symmetry, and the query shape's too. A turn that maps the query shape X
    onto itself gives exactly the same query cloud, so nothing in it tells the two poses
    apart, and its ground truth is a coin toss between them. (The paper assumes the two shapes
    share one symmetry.) Orders 1 | 2 | 4 nest, and 0 (round) contains them all, so the union
    of the two groups is the larger one, about its own shape's axis; the model's when equal."""

    def size(order: int) -> float:
        return np.inf if order == 0 else order

    return query if size(query[0]) > size(model[0]) else model


def nearest_symmetric_pose(
    rot_est: np.ndarray,
    rot_true: np.ndarray,
    trans_true: np.ndarray,
    rotation_order: int,
    centre: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Of the equally correct poses of a CAD model, the one whose rotation is nearest rot_est.

    A turn S about the vertical axis through `centre` c maps the model Y onto itself, so
    R* Y + p* = (R* S) Y + (p* + R* (c - S c)): a pose off by S in rotation is off by
    R* (c - S c) in translation too, and both errors are measured against that pose.
    rotation_order: 1 identity only, 2, 4, ..., 0 every angle. rot_est must be finite.
    """
    if rotation_order == 0:
        # max over theta of tr(R_y(theta)^T A), A = R*^T R_est, in closed form.
        a = rot_true.T @ rot_est
        (turn,) = rotations_about_up_by(np.arctan2(a[0, 2] - a[2, 0], a[0, 0] + a[2, 2]))
    else:
        turns = rotations_about_up(rotation_order)
        turn = min(turns, key=lambda t: rotation_error_deg(rot_est, rot_true @ t))
    return rot_true @ turn, trans_true + rot_true @ (centre - turn @ centre)


def rre_symmetric(rot_est: np.ndarray, rot_true: np.ndarray, rotation_order: int) -> float:
    """RRE to the nearest equally correct pose R* S, S a rotation about the CAD model's up axis
    mapping it onto itself: `rotation_order` of them (1: identity only; 0: every angle). The
    rotation part of nearest_symmetric_pose, which the eval's records use."""
    if not np.all(np.isfinite(rot_est)):
        return float("inf")
    rot, _ = nearest_symmetric_pose(rot_est, rot_true, np.zeros(3), rotation_order, np.zeros(3))
    return rotation_error_deg(rot_est, rot)


# A turn about up maps a shape onto itself when the Chamfer distance between the shape and the
# turned shape is at most this many times the sampling floor: the Chamfer distance between two
# disjoint random samples of the shape itself (docs/evaluation.md, "Metrics").
SYMMETRY_TOLERANCE = 1.5
# Points per sample (at most; half the shape's when it has fewer than twice this). Large
# samples keep the floor low, so that a turn that moves only the legs still shows.
SYMMETRY_POINTS = 7_000
MIN_SYMMETRY_POINTS = 1_000
_ROUND_DEG = (45.0, 30.0)  # a 4-fold shape that these turns also map onto itself is round


def detect_rotation_order(xyz: np.ndarray, seed: int = 0) -> int:
    """The rotations about +y that map a shape in canonical pose onto itself, from its points:
    1 (none but the identity), 2 (a half turn), 4 (quarter turns) or 0 (every angle: round).

    A turn by theta about the vertical axis through the shape's centroid is a symmetry when
    d_CD(A, turned B) <= SYMMETRY_TOLERANCE x d_CD(A, B), A and B two disjoint random samples
    of the shape of SYMMETRY_POINTS each (the floor is what sampling alone gives).
    Quarter turns count only when the half turn does too, and roundness only on top of them.
    """
    xyz = np.asarray(xyz, np.float64)
    n = min(SYMMETRY_POINTS, len(xyz) // 2)
    if n < MIN_SYMMETRY_POINTS:
        raise ValueError(
            f"symmetry detection needs at least {2 * MIN_SYMMETRY_POINTS} points; got {len(xyz)}"
        )
    idx = np.random.default_rng(seed).permutation(len(xyz))
    a, b = xyz[idx[:n]], xyz[idx[n : 2 * n]]
    tree_a = cKDTree(a)
    centre = symmetry_centre(xyz)

    def distance(b_xyz: np.ndarray) -> float:
        return float(tree_a.query(b_xyz)[0].mean() + cKDTree(b_xyz).query(a)[0].mean())

    floor = distance(b)

    def maps_onto_itself(degrees: float) -> bool:
        (turn,) = rotations_about_up_by(np.radians(degrees))
        return distance((b - centre) @ turn.T + centre) <= SYMMETRY_TOLERANCE * floor

    if not maps_onto_itself(180.0):
        return 1
    if not maps_onto_itself(90.0):
        return 2
    return 0 if all(maps_onto_itself(d) for d in _ROUND_DEG) else 4


def rotations_about_up_by(angles) -> list[np.ndarray]:
    """Rotations about +y by each of `angles` (radians)."""
    angles = np.atleast_1d(np.asarray(angles, np.float64))
    c, s = np.cos(angles), np.sin(angles)
    return [
        np.array([[ci, 0.0, si], [0.0, 1.0, 0.0], [-si, 0.0, ci]])
        for ci, si in zip(c, s, strict=True)
    ]


def rte(trans_est: np.ndarray, trans_true: np.ndarray) -> float:
    """||p_est - p*||_2; inf for a failed pose."""
    if not np.all(np.isfinite(trans_est)):
        return float("inf")
    return float(np.linalg.norm(trans_est - trans_true))


def scd(query_xyz: np.ndarray, cad_xyz: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> float:
    """Mean distance from each query point to its nearest point of the posed CAD model R Y + p
    (the service's SCD; the paper's sums squared distances); inf for a failed pose."""
    if not (np.all(np.isfinite(rot)) and np.all(np.isfinite(trans))):
        return float("inf")
    dist, _ = cKDTree(cad_xyz).query((query_xyz - trans) @ rot, k=1)
    return float(np.mean(dist))


def scd_after_icp(
    query_xyz: np.ndarray,
    cad_xyz: np.ndarray,
    rot: np.ndarray,
    trans: np.ndarray,
    max_distance: float,
    iterations: int = 20,
) -> float:
    """The SCD of a pose after the service's trimmed ICP polish from it (max_distance in data
    units): how well the true pose fits a different instance, once it gets the same polish as an
    answer does."""
    cad, query = np.asarray(cad_xyz, np.float64), np.asarray(query_xyz, np.float64)
    scorer = ChamferScorer(cad)
    rot, trans = icp_refine(query, cad, scorer, rot, trans, max_distance, iterations)
    return scorer.scd(query, rot, trans)


def chamfer_matrix(
    rows: Sequence[np.ndarray],
    cols: Sequence[np.ndarray],
    n_points: int = CHAMFER_POINTS,
    centred: bool = False,
) -> np.ndarray:
    """(len(rows), len(cols)) Chamfer distances d_CD = SCD(X, Y) + SCD(Y, X), each SCD a mean
    nearest-neighbour distance, between canonical-pose shapes (n_points of each, seeded).
    centred: each shape moved to its centroid first (the retrieval relevance: the shape files'
    origin is where the dataset placed them, which no query under a random pose shows)."""
    rng = np.random.default_rng(0)
    if centred:
        rows, cols = [x - x.mean(0) for x in rows], [y - y.mean(0) for y in cols]
    pick = [_sample(x, n_points, rng) for x in rows], [_sample(y, n_points, rng) for y in cols]
    trees = [cKDTree(y) for y in pick[1]]
    out = np.empty((len(rows), len(cols)))
    for i, x in enumerate(pick[0]):
        tree_x = cKDTree(x)
        for j, (y, tree_y) in enumerate(zip(pick[1], trees, strict=True)):
            out[i, j] = tree_y.query(x, k=1)[0].mean() + tree_x.query(y, k=1)[0].mean()
    return out


def _sample(xyz: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return xyz if len(xyz) <= n else xyz[rng.choice(len(xyz), n, replace=False)]


def m_of(n_database: int, tau: float = 0.1) -> int:
    """M = tau x |database|, at least 1 (Precision@M, P_G)."""
    return max(1, int(round(tau * n_database)))


def positive_set(cd_row: np.ndarray, m: int) -> np.ndarray:
    """P_G: indices of the m database models nearest by Chamfer distance (rank <= tau |Y|)."""
    return np.argsort(cd_row, kind="stable")[:m]


def precision_at_m(retrieved: Sequence[int], cd_row: np.ndarray, m: int) -> float:
    """(1/M) x the number of the top-M retrieved models that are in P_G; in [0, 1]."""
    positives = set(positive_set(cd_row, m).tolist())
    return sum(int(i) in positives for i in list(retrieved)[:m]) / m


def top1_cd(retrieved_top1: int, cd_row: np.ndarray, cd_database: np.ndarray) -> float:
    """Chamfer distance between the top-1 retrieved model and the ground-truth most similar one
    (0 when they are the same model); cd_database is the (|Y|, |Y|) matrix."""
    return float(cd_database[retrieved_top1, int(np.argmin(cd_row))])


def percent_below(values: Sequence[float], thresholds: Sequence[float]) -> list[float]:
    """Percentage of values <= each threshold (failures are inf, so never below)."""
    v = np.asarray(values, dtype=np.float64)
    return [float(100.0 * np.mean(v <= t)) if len(v) else float("nan") for t in thresholds]
