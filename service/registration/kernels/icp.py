"""The ICP polish's loop, compiled (numba): nearest points within reach on the CAD model's cell
grid (service/cellgrid.py), pair moments and rigid or yaw-only fits (service/geometry/kernels.py),
step after step, in one call (icp.icp_refine).

Why compiled: per step the Python loop spent more on numpy's fixed costs than on the search
(256 points in verification). The same searches, moments and fits as that loop, in the same
order (a test).

The kernel has an explicit signature, so it is compiled when this module is imported (the
service's start-up), never inside a request, and cached (service/jit.py).
"""

import numpy as np

from service.cellgrid import grid_nearest
from service.geometry.kernels import fit_from_moments, pair_moments
from service.jit import compiled


@compiled(
    "Tuple((f8[:, ::1], f8[::1]))(f8[:, ::1], f8[:, ::1], i4[::1], i4[::1], f8[::1], f8, "
    "i8, i8, i8, f8[:, ::1], f8[::1], f8, i8, f8[:, ::1])"
)
def icp_pose(query, cad, order, starts, origin, cell, nx, ny, nz, rot, trans, reach, steps, frame):
    """icp.icp_refine's loop, in one call: up to `steps` times, each query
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
        new_rot, new_trans = fit_from_moments(cad_mean, query_mean, cov, frame)
        moved = False
        for a in range(3):
            moved = moved or abs(new_trans[a] - trans[a]) > 1e-6 + 1e-5 * abs(trans[a])
            for b in range(3):
                moved = moved or abs(new_rot[a, b] - rot[a, b]) > 1e-5 + 1e-5 * abs(rot[a, b])
        rot, trans = new_rot, new_trans
        if not moved:
            break
    return rot, trans
