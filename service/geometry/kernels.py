"""The geometry's inner loops, compiled (numba): the closed-form rigid fits of RANSAC's 3-point
samples, the rigid and the yaw-only (gravity) fits from two point sets' moments and the
moments of paired points (RANSAC's refinement, the ICP steps), and the distance-field lookup of
many poses' truncated SCDs.

Why compiled: at registration's sizes (250-1,000 samples, a few hundred query points, about 140
fits from moments of a table at top_k=3) numpy's fixed cost per operation and its temporaries
were most of the time: its batched SVD of the minimal samples (one LAPACK call per 3x3 matrix)
was a third of RANSAC's, and its per-call cost 4/5 of a fit from moments. Each kernel does what
the numpy code it replaced did, in the same floating-point type and order where that decides
an answer; kabsch_from_moments gives numpy's R and p to the bit (a test).

The public kernels have explicit signatures, so they are compiled when this module is imported
(the service's start-up), never inside a request, and cached (service/jit.py).
"""

import numpy as np

from service.jit import compiled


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


@compiled("Tuple((f8[:, ::1], f8[::1]))(f8[::1], f8[::1], f8[:, ::1], f8[:, ::1])")
def yaw_from_moments(src_mean, dst_mean, cov, frame):
    """geometry.kabsch_about_axis from the two point sets' means (3,) and cross-covariance
    sum (s - s̄)(d - d̄)^T (3, 3), the moments kabsch_from_moments takes: the source stood
    upright (s -> tilt s, so H -> tilt H), then the 2-D Procrustes angle in the plane (a, b)
    normal to up, atan2(a.H b - b.H a, a.H a + b.H b); R = rotation_about(up, angle) @ tilt,
    p = d̄ - R s̄. frame (6, 3): rows tilt (3), a, b, up (rigid.YawFit.frame). The same pose as
    kabsch_about_axis to rounding (a test), and R @ UP = up exactly as rotation_about keeps up."""
    tilt = frame[0:3]
    a, b, up = frame[3], frame[4], frame[5]
    h = tilt @ cov
    sin = a @ (h @ b) - b @ (h @ a)
    cos = a @ (h @ a) + b @ (h @ b)
    angle = np.arctan2(sin, cos)
    k = np.zeros((3, 3))
    k[0, 1], k[0, 2], k[1, 2] = -up[2], up[1], -up[0]  # skew(up), as rigid.rotation_about
    k[1, 0], k[2, 0], k[2, 1] = up[2], -up[1], up[0]
    turn = np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)
    rot = np.ascontiguousarray(turn @ tilt)
    return rot, dst_mean - rot @ src_mean


@compiled("Tuple((f8[:, ::1], f8[::1]))(f8[::1], f8[::1], f8[:, ::1], f8[:, ::1])")
def fit_from_moments(src_mean, dst_mean, cov, frame):
    """The fit of RANSAC's refinement and the ICP steps from the pairs' moments: rigid
    (kabsch_from_moments) when frame has no rows, yaw-only about up (yaw_from_moments, frame:
    rigid.YawFit.frame) otherwise; one compiled path for both."""
    if frame.shape[0] == 0:
        return kabsch_from_moments(src_mean, dst_mean, cov)
    return yaw_from_moments(src_mean, dst_mean, cov, frame)


@compiled("Tuple((f8[:, :, ::1], f8[:, ::1]))(f8[:, :, ::1], f8[:, :, ::1], f8[:, ::1])")
def fit_yaw_batched(src, dst, frame):
    """rigid.YawFit on many point sets src, dst (n, M, 3): each set's moments (centred in a
    second pass, as pair_moments), then yaw_from_moments. RANSAC's 3-point samples, which
    numpy fitted in a dozen whole-batch operations per batch."""
    n, m = src.shape[0], src.shape[1]
    rot, trans = np.empty((n, 3, 3)), np.empty((n, 3))
    src_mean, dst_mean, cov = np.empty(3), np.empty(3), np.empty((3, 3))
    for r in range(n):
        for a in range(3):
            total_s, total_d = 0.0, 0.0
            for i in range(m):
                total_s += src[r, i, a]
                total_d += dst[r, i, a]
            src_mean[a], dst_mean[a] = total_s / max(m, 1), total_d / max(m, 1)
        cov[:] = 0.0
        for i in range(m):
            for a in range(3):
                sa = src[r, i, a] - src_mean[a]
                for b in range(3):
                    cov[a, b] += sa * (dst[r, i, b] - dst_mean[b])
        rot[r], trans[r] = yaw_from_moments(src_mean, dst_mean, cov, frame)
    return rot, trans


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
