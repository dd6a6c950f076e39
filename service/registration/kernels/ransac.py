"""RANSAC's inner loops, compiled (numba): the guided draws, sample checks, inlier counts and masks,
the pick of distinct top hypotheses, the gathering of the correspondences, and the refinement of
the best pose (its rigid or yaw-only fits from pair moments: service/geometry/kernels.py).

Why compiled: in numpy each of these was a few dozen whole-array operations per batch, and at
RANSAC's sizes (250-1,000 samples, 256-6,000 correspondences) numpy's fixed cost per operation
and its temporaries were most of the time: a table's RANSAC was 40% of its request. A loop per
sample also stops at the first compatible draw instead of checking all of them.

Each kernel does what the numpy code it replaced did, in the same floating-point type and
order where that decides a comparison (the edge checks in float32, as the correspondences are
gathered), so a seed draws the same samples. The inlier counts are direct residuals
|R s + p - d|^2, which are more accurate than the expanded matrix product they replace.

The public kernels have explicit signatures, so they are compiled when this module is imported
(the service's start-up), never inside a request, and cached (service/jit.py).
"""

import numpy as np

from service.geometry.kernels import fit_from_moments, pair_moments
from service.jit import compiled


@compiled()
def _compatible(both, a, b, sim_sq, min_edge_sq):
    """Whether correspondences a and b (rows of both: src xyz, dst xyz) can both be right: the
    edge between them has the same length on both sides (to sqrt(sim_sq)) and is not short.
    float32 throughout, as `both` holds the rows (the float64 points would round some
    borderline edges the other way, and a seed would draw other samples)."""
    g0 = both[a, 0] - both[b, 0]
    g1 = both[a, 1] - both[b, 1]
    g2 = both[a, 2] - both[b, 2]
    g3 = both[a, 3] - both[b, 3]
    g4 = both[a, 4] - both[b, 4]
    g5 = both[a, 5] - both[b, 5]
    src_sq = g0 * g0 + g1 * g1 + g2 * g2
    dst_sq = g3 * g3 + g4 * g4 + g5 * g5
    return min(src_sq, dst_sq) >= sim_sq * max(src_sq, dst_sq) and dst_sq >= min_edge_sq


@compiled("i8[:, ::1](f4[:, ::1], i8[:, ::1], i8[:, ::1], i8[:, ::1], f4, f4)")
def guided_triples(both, first, second_tries, third_tries, sim_sq, min_edge_sq):
    """Index triples (n, 3) of guided samples: each row's first index, the first of its second
    tries compatible with it, and the first of its third tries compatible with both. A row
    where either finds none repeats its first index (the sample check drops it).

    both: (m, 6) float32 rows; first: (n, 1) int64; *_tries: (n, tries) int64; sim_sq and
    min_edge_sq: float32 (the squared edge-length ratio and shortest edge)."""
    n, tries = second_tries.shape
    idx = np.empty((n, 3), np.int64)
    for r in range(n):
        a = first[r, 0]
        b = -1
        for t in range(tries):
            if _compatible(both, a, second_tries[r, t], sim_sq, min_edge_sq):
                b = second_tries[r, t]
                break
        c = -1
        if b >= 0:
            for t in range(tries):
                d = third_tries[r, t]
                if _compatible(both, a, d, sim_sq, min_edge_sq) and _compatible(
                    both, b, d, sim_sq, min_edge_sq
                ):
                    c = d
                    break
        if c >= 0:
            idx[r, 0], idx[r, 1], idx[r, 2] = a, b, c
        else:
            idx[r, 0], idx[r, 1], idx[r, 2] = a, a, a
    return idx


@compiled()
def _edge(p, r, i, j):
    """|vertex i - vertex j| of sample r of p (n, 3, 3)."""
    x = p[r, i, 0] - p[r, j, 0]
    y = p[r, i, 1] - p[r, j, 1]
    z = p[r, i, 2] - p[r, j, 2]
    return np.sqrt(x * x + y * y + z * z)


@compiled("b1[::1](f8[:, :, ::1], f8[:, :, ::1], i8[:, ::1], f8, f8)")
def valid_samples(src_tri, dst_tri, idx, similarity, min_area2):
    """Mask (n,) of samples with distinct indices, every edge of the same length on both sides
    (to `similarity`) and a source triangle whose doubled area exceeds min_area2.
    src_tri, dst_tri: (n, 3, 3) float64, the samples' points; idx: (n, 3) their indices."""
    n = idx.shape[0]
    ok = np.empty(n, np.bool_)
    for r in range(n):
        i0, i1, i2 = idx[r, 0], idx[r, 1], idx[r, 2]
        good = i0 != i1 and i0 != i2 and i1 != i2
        for i, j in ((0, 1), (0, 2), (1, 2)):
            s, d = _edge(src_tri, r, i, j), _edge(dst_tri, r, i, j)
            good = good and min(s, d) >= similarity * max(s, d)
        ax = src_tri[r, 1, 0] - src_tri[r, 0, 0]
        ay = src_tri[r, 1, 1] - src_tri[r, 0, 1]
        az = src_tri[r, 1, 2] - src_tri[r, 0, 2]
        bx = src_tri[r, 2, 0] - src_tri[r, 0, 0]
        by = src_tri[r, 2, 1] - src_tri[r, 0, 1]
        bz = src_tri[r, 2, 2] - src_tri[r, 0, 2]
        nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        ok[r] = good and np.sqrt(nx * nx + ny * ny + nz * nz) > min_area2
    return ok


@compiled("i8[::1](f8[:, ::1], f8[:, ::1], f8[:, :, ::1], f8[:, ::1], f8)")
def count_inliers(src, dst, rot, trans, thr_sq):
    """Inlier counts (H,) of poses rot (H, 3, 3), trans (H, 3) on the pairs src <-> dst, given
    as (3, S) component rows: the loop over pairs then runs on contiguous vectors (SIMD)."""
    counts = np.zeros(rot.shape[0], np.int64)
    for h in range(rot.shape[0]):
        r00, r01, r02 = rot[h, 0, 0], rot[h, 0, 1], rot[h, 0, 2]
        r10, r11, r12 = rot[h, 1, 0], rot[h, 1, 1], rot[h, 1, 2]
        r20, r21, r22 = rot[h, 2, 0], rot[h, 2, 1], rot[h, 2, 2]
        tx, ty, tz = trans[h, 0], trans[h, 1], trans[h, 2]
        c = 0
        for s in range(src.shape[1]):
            x, y, z = src[0, s], src[1, s], src[2, s]
            rx = r00 * x + r01 * y + r02 * z + tx - dst[0, s]
            ry = r10 * x + r11 * y + r12 * z + ty - dst[1, s]
            rz = r20 * x + r21 * y + r22 * z + tz - dst[2, s]
            c += rx * rx + ry * ry + rz * rz < thr_sq
        counts[h] = c
    return counts


@compiled("b1[::1](f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[::1], f8)")
def inlier_mask(src, dst, rot, trans, thr_sq):
    """Which pairs (S,) the pose rot (3, 3), trans (3,) maps within the threshold; src, dst as
    (3, S) component rows."""
    mask = np.empty(src.shape[1], np.bool_)
    for s in range(src.shape[1]):
        x, y, z = src[0, s], src[1, s], src[2, s]
        rx = rot[0, 0] * x + rot[0, 1] * y + rot[0, 2] * z + trans[0] - dst[0, s]
        ry = rot[1, 0] * x + rot[1, 1] * y + rot[1, 2] * z + trans[1] - dst[1, s]
        rz = rot[2, 0] * x + rot[2, 1] * y + rot[2, 2] * z + trans[2] - dst[2, s]
        mask[s] = rx * rx + ry * ry + rz * rz < thr_sq
    return mask


@compiled("i8[::1](f8[:, :, ::1], i8[::1], i8, f8, i8)")
def distinct_top(rot, score, k, cos_min, look):
    """Indices of up to k highest-scoring rotations (n, 3, 3), each farther than
    arccos(cos_min) from every higher-scoring one kept: greedy in score order (ties by index),
    among the `look` best only."""
    order = np.argsort(-score, kind="mergesort")[:look]
    kept = np.empty(min(k, len(order)), np.int64)
    n_kept = 0
    for c in order:
        if n_kept >= k:
            break
        free = True
        for q in range(n_kept):
            o = kept[q]
            trace = 0.0
            for i in range(3):
                for j in range(3):
                    trace += rot[c, i, j] * rot[o, i, j]
            if (trace - 1.0) / 2.0 > cos_min:  # cos of the angle between the two rotations
                free = False
                break
        if free:
            kept[n_kept] = c
            n_kept += 1
    return kept[:n_kept]


_GATHERED = "Tuple((f4[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1]))"


@compiled(
    [
        _GATHERED + "(f4[:, ::1], f4[:, ::1], i8[::1], i8[::1])",
        _GATHERED + "(f8[:, ::1], f8[:, ::1], i8[::1], i8[::1])",
    ]
)
def gather_pairs(src_points, dst_points, src_index, dst_index):
    """The correspondences src_points[src_index[i]] <-> dst_points[dst_index[i]] in the forms
    RANSAC reads them: both (M, 6) float32 (src xyz, dst xyz: the guided draws' edge checks),
    src and dst (M, 3) float64 (the fits) and their (3, M) component rows (the inlier counts).
    One pass instead of two gathers, a concatenation, casts and transposes: about 0.2 ms per
    correspondence set, and a table at top_k=3 has 27 of them."""
    m = src_index.shape[0]
    for i in range(m):  # compiled code does not check bounds: a wrong index would read garbage
        if not (
            0 <= src_index[i] < src_points.shape[0] and 0 <= dst_index[i] < dst_points.shape[0]
        ):
            raise ValueError("RANSAC pair indices out of range of their points")
    both = np.empty((m, 6), np.float32)
    src, dst = np.empty((m, 3)), np.empty((m, 3))
    src_rows, dst_rows = np.empty((3, m)), np.empty((3, m))
    for i in range(m):
        for a in range(3):
            s = src_points[src_index[i], a]
            d = dst_points[dst_index[i], a]
            both[i, a], both[i, 3 + a] = np.float32(s), np.float32(d)
            src[i, a], dst[i, a] = s, d
            src_rows[a, i], dst_rows[a, i] = s, d
    return both, src, dst, src_rows, dst_rows


@compiled(
    "Tuple((f8[:, ::1], f8[::1], b1[::1]))"
    "(f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[::1], f8, i8, f8[:, ::1])"
)
def refine_pose(src, dst, src_rows, dst_rows, rot, trans, thr_sq, rounds, frame):
    """RANSAC's polish of a pose (ransac._refine), in one call: up to `rounds` re-fits on all
    inliers (from their moments: fit_from_moments, rigid when frame has no rows, else the yaw
    about up of rigid.YawFit.frame), each kept unless it loses inliers, stopping once the
    inliers repeat. The pairs src[i] <-> dst[i] (M, 3), and as (3, M) rows for the inlier
    masks. Returns the pose and its inliers (M,). The same kernels and order as the Python
    loop it replaced, so the same rigid pose to the bit (a test); a table at top_k=3 polishes
    about 30 sets, and the loop's numpy calls were most of each polish."""
    identity = np.arange(src.shape[0])  # the pairs are fixed: src[i] <-> dst[i]
    inliers = inlier_mask(src_rows, dst_rows, rot, trans, thr_sq)
    count = inliers.sum()
    for _ in range(rounds):
        _, src_mean, dst_mean, cov = pair_moments(src, dst, identity, inliers)
        new_rot, new_trans = fit_from_moments(src_mean, dst_mean, cov, frame)
        new_inliers = inlier_mask(src_rows, dst_rows, new_rot, new_trans, thr_sq)
        new_count = new_inliers.sum()
        if new_count < count:
            break
        same = np.array_equal(new_inliers, inliers)
        rot, trans, inliers, count = new_rot, new_trans, new_inliers, new_count
        if same:  # the next round would fit the same inliers again: the same pose
            break
    return rot, trans, inliers
