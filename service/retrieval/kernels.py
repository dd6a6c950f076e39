"""The re-ranking's inner loops, compiled (numba): the query's distance field, and the aligned
Chamfer distance of every shortlisted model in one call (rerank.aligned_chamfer's arithmetic).

Why compiled: the re-ranking scores about 20 models, and per model the numpy between its two
field lookups (the poses, the selection of the best, the inverse poses: about ten small calls)
cost more than the lookups did; the query's field was filled by a KD-tree search per grid node.
Each kernel does what the code it replaced did, in the same floating-point order, so the
distances are the same to the bit (tests/service/retrieval/test_kernels.py).

The kernels have explicit signatures: compiled at import (the service's start-up), never inside
a request, and cached (service/jit.py).
"""

import numpy as np

from service.jit import compiled


@compiled("f8[:, :, ::1](f8[:, ::1], f8[::1], f8[::1], f8[::1], f8, f8)")
def nearest_within(points, xs, ys, zs, cell, truncate):
    """For every node (xs[i], ys[j], zs[k]) of a regular grid of step `cell`, the distance to
    its nearest point of points (P, 3) when that is under `truncate`, else inf: what
    NearestPoint.query(nodes, truncate) answers (the same squared sum, dx, dy, dz in order, and
    its square root), found by visiting each point's neighbourhood of nodes instead of
    searching a tree from every node."""
    nx, ny, nz = xs.shape[0], ys.shape[0], zs.shape[0]
    best = np.full((nx, ny, nz), np.inf)
    inv = 1.0 / cell
    for p in range(points.shape[0]):
        px, py, pz = points[p, 0], points[p, 1], points[p, 2]
        # The nodes within truncate on each axis, and one more each side: rounding cannot
        # drop a node within reach.
        i0 = max(int(np.ceil((px - truncate - xs[0]) * inv)) - 1, 0)
        i1 = min(int(np.floor((px + truncate - xs[0]) * inv)) + 1, nx - 1)
        j0 = max(int(np.ceil((py - truncate - ys[0]) * inv)) - 1, 0)
        j1 = min(int(np.floor((py + truncate - ys[0]) * inv)) + 1, ny - 1)
        k0 = max(int(np.ceil((pz - truncate - zs[0]) * inv)) - 1, 0)
        k1 = min(int(np.floor((pz + truncate - zs[0]) * inv)) + 1, nz - 1)
        for i in range(i0, i1 + 1):
            dx = xs[i] - px
            for j in range(j0, j1 + 1):
                dy = ys[j] - py
                dxy = dx * dx + dy * dy
                for k in range(k0, k1 + 1):
                    dz = zs[k] - pz
                    d2 = dxy + dz * dz
                    if d2 < best[i, j, k]:
                        best[i, j, k] = d2
    bound = truncate * truncate
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                d2 = best[i, j, k]
                best[i, j, k] = np.sqrt(d2) if d2 < bound else np.inf
    return best


@compiled()
def _field_mean(bits, offset, nx, ny, nz, o0, o1, o2, inv_cell, truncate, half, points, first,
                last, t0, t1, t2, r00, r01, r02, r10, r11, r12, r20, r21, r22):  # fmt: skip
    """geometry.kernels.field_mean_distance for one pose, in scalars: the mean over
    points[first:last] of the field's value at the node nearest to (x - t) @ r (r's rows
    r0., r1., r2.), `truncate` off the grid; the field is bits[offset:] of shape (nx, ny, nz)
    at origin (o0, o1, o2)."""
    total = 0.0
    for s in range(first, last):
        dx, dy, dz = points[s, 0] - t0, points[s, 1] - t1, points[s, 2] - t2
        fi = np.rint((dx * r00 + dy * r10 + dz * r20 - o0) * inv_cell)
        fj = np.rint((dx * r01 + dy * r11 + dz * r21 - o1) * inv_cell)
        fk = np.rint((dx * r02 + dy * r12 + dz * r22 - o2) * inv_cell)
        if 0.0 <= fi < nx and 0.0 <= fj < ny and 0.0 <= fk < nz:
            total += half[bits[offset + (int(fi) * ny + int(fj)) * nz + int(fk)]]
        else:
            total += truncate
    return total / (last - first)


_SIGNATURE = (
    "f8[::1](u2[::1], i8[:, ::1], f8[:, ::1], f8[::1], f8[::1], f8[:, ::1], f8[:, :, :, ::1], "
    "f8[:, :, ::1], f8[:, ::1], i8[::1], u2[::1], i8[::1], f8[::1], f8, f8, i8, f8[::1])"
)


@compiled(_SIGNATURE)
def aligned_chamfers(
    bits, dims, origins, inv_cells, truncates, query_sub, rot, trans, cad_subs, cad_starts,
    query_bits, query_dims, query_origin, query_inv_cell, query_truncate, backward_poses, half,
):  # fmt: skip
    """rerank.aligned_chamfer of M models at once: (M,) the lowest over each model's H poses
    rot (M, H, 3, 3), trans (M, H, 3) of forward + backward, the backward term (model ->
    query) only for its `backward_poses` best poses by the forward term (query -> model; ties:
    the first pose).

    Model m's distance field is bits[dims[m, 0]:] of shape dims[m, 1:] (float16 bits, C
    order), at origins[m], 1 / cell inv_cells[m]; its subsample is cad_subs[cad_starts[m]:
    cad_starts[m + 1]]. The query's field: query_bits of shape query_dims (3,). half:
    geometry.kernels.HALF_TO_FLOAT. The sums run over the points in order, as
    field_mean_distance's, and each mean is the sum divided by the count."""
    n_models, n_poses, n_query = rot.shape[0], rot.shape[1], query_sub.shape[0]
    keep = min(backward_poses, n_poses)
    out = np.empty(n_models)
    forward = np.empty(n_poses)
    taken = np.zeros(n_poses, np.bool_)
    qx, qy, qz = query_dims[0], query_dims[1], query_dims[2]
    q0, q1, q2 = query_origin[0], query_origin[1], query_origin[2]
    for m in range(n_models):
        offset, nx, ny, nz = dims[m, 0], dims[m, 1], dims[m, 2], dims[m, 3]
        o0, o1, o2 = origins[m, 0], origins[m, 1], origins[m, 2]
        for h in range(n_poses):
            forward[h] = _field_mean(
                bits, offset, nx, ny, nz, o0, o1, o2, inv_cells[m], truncates[m], half,
                query_sub, 0, n_query, trans[m, h, 0], trans[m, h, 1], trans[m, h, 2],
                rot[m, h, 0, 0], rot[m, h, 0, 1], rot[m, h, 0, 2],
                rot[m, h, 1, 0], rot[m, h, 1, 1], rot[m, h, 1, 2],
                rot[m, h, 2, 0], rot[m, h, 2, 1], rot[m, h, 2, 2],
            )  # fmt: skip
        taken[:] = False
        lowest = np.inf
        for _ in range(keep):
            # The next best pose by the forward term; a stable sort's order on ties.
            h = -1
            for g in range(n_poses):
                if not taken[g] and (h < 0 or forward[g] < forward[h]):
                    h = g
            taken[h] = True
            # The inverse pose R^T, -R^T p: x' = (c - a) @ R^T, the sum over j in order as
            # numpy's einsum.
            r00, r01, r02 = rot[m, h, 0, 0], rot[m, h, 0, 1], rot[m, h, 0, 2]
            r10, r11, r12 = rot[m, h, 1, 0], rot[m, h, 1, 1], rot[m, h, 1, 2]
            r20, r21, r22 = rot[m, h, 2, 0], rot[m, h, 2, 1], rot[m, h, 2, 2]
            t0, t1, t2 = trans[m, h, 0], trans[m, h, 1], trans[m, h, 2]
            a0 = -(r00 * t0 + r10 * t1 + r20 * t2)
            a1 = -(r01 * t0 + r11 * t1 + r21 * t2)
            a2 = -(r02 * t0 + r12 * t1 + r22 * t2)
            backward = _field_mean(
                query_bits, 0, qx, qy, qz, q0, q1, q2, query_inv_cell, query_truncate, half,
                cad_subs, cad_starts[m], cad_starts[m + 1], a0, a1, a2,
                r00, r10, r20, r01, r11, r21, r02, r12, r22,
            )  # fmt: skip
            value = forward[h] + backward
            if value < lowest:
                lowest = value
        out[m] = lowest
    return out
