"""The registration engine's inner loops, compiled (numba): RANSAC's guided draws, sample checks,
3-point fits and inlier counts, and the k-nearest selection of feature matching.

Why compiled: in numpy each of these was a few dozen whole-array operations per batch, and at
RANSAC's sizes (250-1,000 samples, 256-6,000 correspondences) numpy's fixed cost per operation
and its temporaries were most of the time: a table's RANSAC was 40% of its request. A loop per
sample also stops at the first compatible draw instead of checking all of them, and a pass per
row of feature distances keeps its k smallest without sorting or striking out.

Each kernel does what the numpy code it replaced did, in the same floating-point type and
order where that decides a comparison (the edge checks in float32, as the correspondences are
gathered), so a seed draws the same samples. The inlier counts are direct residuals
|R s + p - d|^2, which are more accurate than the expanded matrix product they replace.

The public kernels have explicit signatures, so they are compiled when this module is imported
(the service's start-up), never inside a request, and cached (service/jit.py).
"""

import numpy as np

from service.cellgrid import grid_nearest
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


@compiled()
def _triangle_frame(tri, r, mean, frame, coords):
    """Orthonormal frame of centred sample r of tri (n, 3, 3) into frame (3, 3) (rows e1 along
    the first edge, e2, e3 the normal) and its points' in-plane coordinates into coords (2, 3).
    Returns whether the points are collinear. Scalars and caller's buffers: an allocation per
    sample would cost more than the arithmetic."""
    p0x, p0y, p0z = tri[r, 0, 0] - mean[0], tri[r, 0, 1] - mean[1], tri[r, 0, 2] - mean[2]
    ax, ay, az = (
        tri[r, 1, 0] - mean[0] - p0x,
        tri[r, 1, 1] - mean[1] - p0y,
        tri[r, 1, 2] - mean[2] - p0z,
    )
    bx, by, bz = (
        tri[r, 2, 0] - mean[0] - p0x,
        tri[r, 2, 1] - mean[1] - p0y,
        tri[r, 2, 2] - mean[2] - p0z,
    )
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    len1_sq = ax * ax + ay * ay + az * az
    len3 = np.sqrt(nx * nx + ny * ny + nz * nz)
    inv1, inv3 = 1.0 / np.sqrt(max(len1_sq, 1e-300)), 1.0 / max(len3, 1e-300)
    ax, ay, az = ax * inv1, ay * inv1, az * inv1
    nx, ny, nz = nx * inv3, ny * inv3, nz * inv3
    frame[0, 0], frame[0, 1], frame[0, 2] = ax, ay, az
    frame[1, 0], frame[1, 1], frame[1, 2] = ny * az - nz * ay, nz * ax - nx * az, nx * ay - ny * ax
    frame[2, 0], frame[2, 1], frame[2, 2] = nx, ny, nz
    for k in range(3):
        px, py, pz = tri[r, k, 0] - mean[0], tri[r, k, 1] - mean[1], tri[r, k, 2] - mean[2]
        coords[0, k] = px * frame[0, 0] + py * frame[0, 1] + pz * frame[0, 2]
        coords[1, k] = px * frame[1, 0] + py * frame[1, 1] + pz * frame[1, 2]
    return len3 <= 1e-9 * len1_sq


@compiled("Tuple((f8[:, :, ::1], f8[:, ::1], b1[::1]))(f8[:, :, ::1], f8[:, :, ::1])")
def fit_triangles(src_tri, dst_tri):
    """Least-squares rigid fits dst ≈ R src + p of many 3-point samples (n, 3, 3) in closed
    form (geometry.kabsch's triangles): R (n, 3, 3), p (n, 3), and which samples are
    degenerate (collinear: no pose; their R is left for an SVD to fill)."""
    n = src_tri.shape[0]
    rot, trans = np.empty((n, 3, 3)), np.empty((n, 3))
    degenerate = np.zeros(n, np.bool_)
    fs, fd, xy, uv = np.empty((3, 3)), np.empty((3, 3)), np.empty((2, 3)), np.empty((2, 3))
    ms, md = np.empty(3), np.empty(3)
    for r in range(n):
        for a in range(3):
            ms[a] = (src_tri[r, 0, a] + src_tri[r, 1, a] + src_tri[r, 2, a]) / 3.0
            md[a] = (dst_tri[r, 0, a] + dst_tri[r, 1, a] + dst_tri[r, 2, a]) / 3.0
        bad_s = _triangle_frame(src_tri, r, ms, fs, xy)
        bad_d = _triangle_frame(dst_tri, r, md, fd, uv)
        # The best turn in the plane maximises sum_k (u, v)_k . Rz (x, y)_k.
        cos = xy[0, 0] * uv[0, 0] + xy[1, 0] * uv[1, 0]
        sin = xy[0, 0] * uv[1, 0] - xy[1, 0] * uv[0, 0]
        for k in range(1, 3):
            cos += xy[0, k] * uv[0, k] + xy[1, k] * uv[1, k]
            sin += xy[0, k] * uv[1, k] - xy[1, k] * uv[0, k]
        norm = np.sqrt(cos * cos + sin * sin)
        degenerate[r] = bad_s or bad_d or norm == 0.0
        cos, sin = cos / max(norm, 1e-300), sin / max(norm, 1e-300)
        # R = F_dst Rz F_src^T = (cos d1 + sin d2) s1^T + (cos d2 - sin d1) s2^T + d3 s3^T
        for i in range(3):
            g1 = cos * fd[0, i] + sin * fd[1, i]
            g2 = cos * fd[1, i] - sin * fd[0, i]
            for j in range(3):
                rot[r, i, j] = g1 * fs[0, j] + g2 * fs[1, j] + fd[2, i] * fs[2, j]
        for i in range(3):
            trans[r, i] = md[i] - (
                rot[r, i, 0] * ms[0] + rot[r, i, 1] * ms[1] + rot[r, i, 2] * ms[2]
            )
    return rot, trans, degenerate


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


@compiled("Tuple((i8[:, ::1], f4[:, ::1]))(f4[:, ::1], f4[::1], i8)")
def k_smallest_distances(products, base_sq, k):
    """Of each row i, the k columns j with the smallest |b_j|^2 - 2 q_i.b_j (the squared
    distance less |q_i|^2) and those values, smallest first, ties to the lower column.
    products: (n, m) float32 q_i.b_j (one matrix product); base_sq: (m,) |b_j|^2. float32
    arithmetic, as numpy's `products * -2 + base_sq` on the same arrays. One pass per row,
    keeping the k best in order: a compare per entry, almost never more."""
    n, m = products.shape
    idx = np.empty((n, k), np.int64)
    best = np.empty((n, k), np.float32)
    minus_two = np.float32(-2.0)
    for r in range(n):
        filled = 0
        for j in range(m):
            v = minus_two * products[r, j] + base_sq[j]
            if filled == k and not v < best[r, k - 1]:
                continue
            slot = filled if filled < k else k - 1
            while slot > 0 and v < best[r, slot - 1]:  # shift the larger ones down
                best[r, slot], idx[r, slot] = best[r, slot - 1], idx[r, slot - 1]
                slot -= 1
            best[r, slot], idx[r, slot] = v, j
            filled = min(filled + 1, k)
    return idx, best


# float16 -> float64 for every bit pattern: the distance fields are stored as float16, which
# compiled code reads as uint16 bits and converts by table.
HALF_TO_FLOAT = (
    np.arange(1 << 16, dtype=np.uint32).astype(np.uint16).view(np.float16).astype(np.float64)
)


@compiled("f8[::1](u2[:, :, ::1], f8[::1], f8, f8, f8[:, ::1], f8[:, :, ::1], f8[:, ::1], f8[::1])")
def field_mean_distance(grid, origin, inv_cell, truncate, points, rot, trans, half):
    """The mean (H,) over the points (S, 3) of a truncated distance field's value at the grid
    node nearest to x' = R^T (x - p), for each pose rot (H, 3, 3), trans (H, 3) (scd.
    DistanceField.mean_distance). grid: the field's float16 values as bits; half: HALF_TO_FLOAT.
    Points off the grid count as `truncate`."""
    nx, ny, nz = grid.shape
    out = np.empty(rot.shape[0])
    for h in range(rot.shape[0]):
        total = 0.0
        for s in range(points.shape[0]):
            dx = points[s, 0] - trans[h, 0]
            dy = points[s, 1] - trans[h, 1]
            dz = points[s, 2] - trans[h, 2]
            # (x - p) @ R, the row form of R^T (x - p), in grid units
            fi = np.rint(
                (dx * rot[h, 0, 0] + dy * rot[h, 1, 0] + dz * rot[h, 2, 0] - origin[0]) * inv_cell
            )
            fj = np.rint(
                (dx * rot[h, 0, 1] + dy * rot[h, 1, 1] + dz * rot[h, 2, 1] - origin[1]) * inv_cell
            )
            fk = np.rint(
                (dx * rot[h, 0, 2] + dy * rot[h, 1, 2] + dz * rot[h, 2, 2] - origin[2]) * inv_cell
            )
            if 0.0 <= fi < nx and 0.0 <= fj < ny and 0.0 <= fk < nz:
                total += half[grid[int(fi), int(fj), int(fk)]]
            else:
                total += truncate
        out[h] = total / points.shape[0]
    return out


@compiled("Tuple((i8, f8[::1], f8[::1], f8[:, ::1]))(f8[:, ::1], f8[:, ::1], i8[::1], b1[::1])")
def pair_moments(src, dst, src_index, keep):
    """The count n, means (3,) and cross-covariance sum_i (s_i - s̄)(d_i - d̄)^T (3, 3) of the
    pairs src[src_index[i]] <-> dst[i] where keep[i] is set (src (M, 3), dst (N, 3)): a rigid
    fit's inputs without gathering the pairs. For RANSAC's refinement (the inliers of fixed
    pairs: src_index the identity) and the ICP steps (each point's nearest within reach).
    Centred in a second pass (not sum s d^T - n s̄ d̄^T), for accuracy."""
    n = 0
    src_mean, dst_mean = np.zeros(3), np.zeros(3)
    for i in range(dst.shape[0]):
        if keep[i]:
            n += 1
            for a in range(3):
                src_mean[a] += src[src_index[i], a]
                dst_mean[a] += dst[i, a]
    cov = np.zeros((3, 3))
    if n == 0:
        return n, src_mean, dst_mean, cov
    src_mean /= n
    dst_mean /= n
    for i in range(dst.shape[0]):
        if keep[i]:
            j = src_index[i]
            for a in range(3):
                sa = src[j, a] - src_mean[a]
                for b in range(3):
                    cov[a, b] += sa * (dst[i, b] - dst_mean[b])
    return n, src_mean, dst_mean, cov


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


@compiled("Tuple((f8[:, ::1], f8[::1]))(f8[::1], f8[::1], f8[:, ::1])")
def kabsch_from_moments(src_mean, dst_mean, cov):
    """geometry.kabsch_from_moments compiled: the same LAPACK SVD (numba calls it directly) and
    the same products, the same R and p to the bit (a test), without numpy's per-call cost,
    which was 4/5 of a fit's 30 us: the RANSAC refinement and the ICP steps of a table at
    top_k=3 make about 140 fits."""
    u, _, vt = np.linalg.svd(cov)
    rot = vt.T @ u.T
    det = (
        rot[0, 0] * (rot[1, 1] * rot[2, 2] - rot[1, 2] * rot[2, 1])
        - rot[0, 1] * (rot[1, 0] * rot[2, 2] - rot[1, 2] * rot[2, 0])
        + rot[0, 2] * (rot[1, 0] * rot[2, 1] - rot[1, 1] * rot[2, 0])
    )
    if det < 0:  # the best orthogonal map is a reflection: flip the last axis
        vt[2] = -vt[2]
        rot = vt.T @ u.T
    rot = np.ascontiguousarray(rot)
    return rot, dst_mean - rot @ src_mean


@compiled(
    "Tuple((f8[:, ::1], f8[::1], b1[::1]))"
    "(f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[::1], f8, i8)"
)
def refine_rigid(src, dst, src_rows, dst_rows, rot, trans, thr_sq, rounds):
    """RANSAC's polish of a rigid pose (ransac._refine with kabsch), in one call: up to
    `rounds` re-fits on all inliers (from their moments), each kept unless it loses inliers,
    stopping once the inliers repeat. The pairs src[i] <-> dst[i] (M, 3), and as (3, M) rows for
    the inlier masks. Returns the pose and its inliers (M,). The same kernels and order as the
    Python loop it replaced, so the same pose to the bit (a test); a table at top_k=3 polishes
    about 30 sets, and the loop's numpy calls were most of each polish."""
    identity = np.arange(src.shape[0])  # the pairs are fixed: src[i] <-> dst[i]
    inliers = inlier_mask(src_rows, dst_rows, rot, trans, thr_sq)
    count = inliers.sum()
    for _ in range(rounds):
        _, src_mean, dst_mean, cov = pair_moments(src, dst, identity, inliers)
        new_rot, new_trans = kabsch_from_moments(src_mean, dst_mean, cov)
        new_inliers = inlier_mask(src_rows, dst_rows, new_rot, new_trans, thr_sq)
        new_count = new_inliers.sum()
        if new_count < count:
            break
        same = np.array_equal(new_inliers, inliers)
        rot, trans, inliers, count = new_rot, new_trans, new_inliers, new_count
        if same:  # the next round would fit the same inliers again: the same pose
            break
    return rot, trans, inliers


@compiled(
    "Tuple((f8[:, ::1], f8[::1]))(f8[:, ::1], f8[:, ::1], i4[::1], i4[::1], f8[::1], f8, "
    "i8, i8, i8, f8[:, ::1], f8[::1], f8, i8)"
)
def icp_rigid(query, cad, order, starts, origin, cell, nx, ny, nz, rot, trans, reach, steps):
    """icp.icp_refine's loop with a rigid fit, in one call: up to `steps` times, each query
    point's nearest CAD point within `reach` (grid_nearest on the CAD model's cell grid:
    order, starts, origin, cell, nx, ny, nz), then R, p from those pairs' moments; it stops
    when fewer than 3 pairs are left or the pose moved less than 1e-5 (R) and 1e-6 (p).
    query (N, 3), cad (M, 3): float64 points, ``query ≈ R cad + p``. Per step the Python loop
    spent more on numpy's fixed costs than on the search (256 points in verification)."""
    n = query.shape[0]
    in_cad = np.empty((n, 3))
    for _ in range(steps):
        for i in range(n):  # x' = R^T (x - p): the query in the CAD model's frame
            dx, dy, dz = query[i, 0] - trans[0], query[i, 1] - trans[1], query[i, 2] - trans[2]
            for b in range(3):
                in_cad[i, b] = dx * rot[0, b] + dy * rot[1, b] + dz * rot[2, b]
        dist, nearest = grid_nearest(in_cad, cad, order, starts, origin, cell, nx, ny, nz, reach)
        close = dist < reach
        count, cad_mean, query_mean, cov = pair_moments(cad, query, nearest, close)
        if count < 3:
            break
        new_rot, new_trans = kabsch_from_moments(cad_mean, query_mean, cov)
        moved = False
        for a in range(3):
            moved = moved or abs(new_trans[a] - trans[a]) > 1e-6 + 1e-5 * abs(trans[a])
            for b in range(3):
                moved = moved or abs(new_rot[a, b] - rot[a, b]) > 1e-5 + 1e-5 * abs(rot[a, b])
        rot, trans = new_rot, new_trans
        if not moved:
            break
    return rot, trans
