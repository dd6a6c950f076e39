"""Points sorted into a regular grid of cells, for exact searches within a fixed radius.

With cells no smaller than the radius, a point's neighbours within it lie in the 27 cells
around its own, so a search reads a few dozen points, in a compiled loop, instead of walking a
tree from Python. Two searches use it:
- the ICP steps' nearest point within their distance (registration/scd.BoundedNearest), in
  about 0.6 of pykdtree's time on a demo table (scratch);
- the encoder's neighbourhood moments (features/invariants.py): every point's sums over its
  neighbours within a radius, without listing the pairs (with cKDTree's pair search and sparse
  products over the pairs, the encoder's inputs took a quarter longer).

Compiled with numba (service/jit.py): at import, never in a request, cached.
"""

import numpy as np

from service.jit import compiled


class CellGrid:
    """The points xyz (N, 3) indexed by cubic cells of side at least `radius` (CSR: `order`
    lists the points cell by cell, `starts` where each cell's begin), over their bounding box
    plus one cell. It keeps xyz as a float64 array, the caller's own when given one (the
    KD-tree's copy, for a CAD model): only the two index arrays are its own bytes."""

    CELLS_PER_AXIS = 64  # at most: a cloud far larger than the radius gets larger cells

    def __init__(self, xyz: np.ndarray, radius: float):
        if not radius > 0 or not np.isfinite(radius):
            raise ValueError(f"the radius must be positive and finite; got {radius}")
        xyz = np.ascontiguousarray(xyz, np.float64)
        if len(xyz) == 0 or not np.isfinite(xyz).all():
            raise ValueError("a cell grid needs at least one point, all of them finite")
        low, high = xyz.min(axis=0), xyz.max(axis=0)
        self.radius = float(radius)
        self.cell = max(self.radius, float((high - low).max()) / self.CELLS_PER_AXIS)
        self.origin = low - self.cell
        self.shape = tuple(int(n) for n in np.floor((high - self.origin) / self.cell) + 2)
        ijk = np.floor((xyz - self.origin) * (1.0 / self.cell)).astype(np.int64)
        keys = (ijk[:, 0] * self.shape[1] + ijk[:, 1]) * self.shape[2] + ijk[:, 2]
        # int32 indices: a model registered against keeps its grid, so its bytes count.
        self.order = np.argsort(keys, kind="stable").astype(np.int32)
        cells = np.arange(np.prod(self.shape) + 1)
        self.starts = np.searchsorted(keys[self.order], cells).astype(np.int32)
        self.xyz = xyz

    def nearest(self, points: np.ndarray):
        """Distances (P,) and indices (P,) of each point's nearest within the radius; none gives
        distance inf and index N (as cKDTree's distance_upper_bound)."""
        points = np.ascontiguousarray(points, np.float64)
        if not np.isfinite(points).all():
            raise ValueError("nearest-point queries must be finite; got NaN or inf coordinates")
        return grid_nearest(points, *self.layout, self.radius)

    def neighbour_moments(self, values: np.ndarray) -> np.ndarray:
        """For each point i, over the points j within the radius of it (itself included), the
        sums of values[j] (3,), of the 6 distinct entries of values[j] values[j]^T (in triu
        order: xx, xy, xz, yy, yz, zz) and of 1: (N, 10). values (N, 3): the points' coordinates
        in another origin, say (the encoder's inputs sum centred ones)."""
        values = np.ascontiguousarray(values, np.float64)
        if values.shape != self.xyz.shape:
            raise ValueError(f"values must be (N, 3) like the points; got {values.shape}")
        # Both in cell order: the search then reads them in sequence, not through `order`.
        return grid_neighbour_moments(
            self.xyz[self.order], values[self.order], self.order, self.starts, self.origin,
            self.cell, *self.shape, self.radius,
        )  # fmt: skip

    @property
    def layout(self) -> tuple:
        """The grid as the compiled searches take it: xyz, order, starts, origin, cell and the
        cells along x, y, z."""
        return (self.xyz, self.order, self.starts, self.origin, self.cell, *self.shape)

    @property
    def nbytes(self) -> int:
        return self.order.nbytes + self.starts.nbytes  # xyz is the caller's


@compiled()
def _nearest_in_cell(x, y, z, xyz, order, starts, c, best, best_j):
    """The nearer of (best, best_j) and the points of cell c to (x, y, z): (squared, index)."""
    for k in range(starts[c], starts[c + 1]):
        j = order[k]
        dx = x - xyz[j, 0]
        dy = y - xyz[j, 1]
        dz = z - xyz[j, 2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < best:
            best, best_j = d2, j
    return best, best_j


@compiled()
def _gap(v, low, cell):
    """The distance from v to the interval [low, low + cell] (0 inside it)."""
    return max(low - v, 0.0, v - low - cell)


@compiled(
    "Tuple((f8[::1], i8[::1]))"
    "(f8[:, ::1], f8[:, ::1], i4[::1], i4[::1], f8[::1], f8, i8, i8, i8, f8)"
)
def grid_nearest(points, xyz, order, starts, origin, cell, nx, ny, nz, bound):
    """Each point's nearest (P,) among xyz (N, 3), if nearer than `bound` (CellGrid.nearest):
    distance and index, or inf and N.

    order (N,): the indices of xyz cell by cell; starts (nx * ny * nz + 1,): where each cell's
    begin in it; cells of side `cell` >= bound from `origin`, so the 27 cells around a point's
    own hold every point within `bound` of it. The point's own cell is searched first, and a
    neighbouring cell only when its box is nearer than the nearest point so far (most are not,
    once ICP is close). Ties go to the point found first."""
    n, missing = points.shape[0], xyz.shape[0]
    dist = np.empty(n)
    idx = np.empty(n, np.int64)
    inv = 1.0 / cell
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        # The point's cell, clamped to just outside the grid (far points find nothing).
        cx = int(min(max(np.floor((x - origin[0]) * inv), -2.0), nx + 1.0))
        cy = int(min(max(np.floor((y - origin[1]) * inv), -2.0), ny + 1.0))
        cz = int(min(max(np.floor((z - origin[2]) * inv), -2.0), nz + 1.0))
        best, best_j = bound * bound, -1
        own = -1
        if 0 <= cx < nx and 0 <= cy < ny and 0 <= cz < nz:
            own = (cx * ny + cy) * nz + cz
            best, best_j = _nearest_in_cell(x, y, z, xyz, order, starts, own, best, best_j)
        for gx in range(max(cx - 1, 0), min(cx + 2, nx)):
            gap_x = _gap(x, origin[0] + gx * cell, cell)
            gap_x *= gap_x
            if gap_x >= best:
                continue
            for gy in range(max(cy - 1, 0), min(cy + 2, ny)):
                gap_y = _gap(y, origin[1] + gy * cell, cell)
                gap_xy = gap_x + gap_y * gap_y
                if gap_xy >= best:
                    continue
                for gz in range(max(cz - 1, 0), min(cz + 2, nz)):
                    c = (gx * ny + gy) * nz + gz
                    gap_z = _gap(z, origin[2] + gz * cell, cell)
                    if c == own or gap_xy + gap_z * gap_z >= best:
                        continue
                    best, best_j = _nearest_in_cell(x, y, z, xyz, order, starts, c, best, best_j)
        if best_j < 0:
            dist[i], idx[i] = np.inf, missing
        else:
            dist[i], idx[i] = np.sqrt(best), best_j
    return dist, idx


@compiled("f8[:, ::1](f8[:, ::1], f8[:, ::1], i4[::1], i4[::1], f8[::1], f8, i8, i8, i8, f8)")
def grid_neighbour_moments(xyz, values, order, starts, origin, cell, nx, ny, nz, radius):
    """CellGrid.neighbour_moments, with xyz (N, 3) and values (N, 3) in cell order (row k is
    point order[k]); the sums come back in the points' own order. The ten sums are kept in
    registers, and the points are taken cell by cell, so neighbouring points read the same
    rows: 0.7 of the time of summing a precomputed (N, 10) array of moments per neighbour,
    with the same sums to the bit (the same products, added in the same order)."""
    n = xyz.shape[0]
    sums = np.empty((n, 10))
    inv = 1.0 / cell
    radius_sq = radius * radius
    for ii in range(n):
        x, y, z = xyz[ii, 0], xyz[ii, 1], xyz[ii, 2]
        cx = int(np.floor((x - origin[0]) * inv))
        cy = int(np.floor((y - origin[1]) * inv))
        cz = int(np.floor((z - origin[2]) * inv))
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = count = 0.0
        for gx in range(max(cx - 1, 0), min(cx + 2, nx)):
            for gy in range(max(cy - 1, 0), min(cy + 2, ny)):
                row = (gx * ny + gy) * nz
                for k in range(starts[row + max(cz - 1, 0)], starts[row + min(cz + 2, nz)]):
                    dx = x - xyz[k, 0]
                    dy = y - xyz[k, 1]
                    dz = z - xyz[k, 2]
                    if dx * dx + dy * dy + dz * dz <= radius_sq:
                        a, b, c = values[k, 0], values[k, 1], values[k, 2]
                        s0 += a
                        s1 += b
                        s2 += c
                        s3 += a * a
                        s4 += a * b
                        s5 += a * c
                        s6 += b * b
                        s7 += b * c
                        s8 += c * c
                        count += 1.0
        out = sums[order[ii]]
        out[0], out[1], out[2], out[3], out[4] = s0, s1, s2, s3, s4
        out[5], out[6], out[7], out[8], out[9] = s5, s6, s7, s8, count
    return sums
