"""Single-direction Chamfer distance (SCD), the score that picks the best pose."""

import numpy as np
from pykdtree.kdtree import KDTree
from scipy import ndimage

from service.cellgrid import CellGrid
from service.geometry import kernels


class NearestPoint:
    """Exact nearest-neighbour search in a fixed 3-D point set (pykdtree).

    Why not scipy's cKDTree: the same answers at about half its time per query point (less
    again on 2 OpenMP threads), and these searches (every ICP step, every exact SCD) were
    the largest single cost of a registration.
    """

    def __init__(self, xyz: np.ndarray):
        self.xyz = np.ascontiguousarray(xyz, np.float64)  # the tree's points (shared, not copied)
        self._tree = KDTree(self.xyz)

    def query(self, points: np.ndarray, bound: float = np.inf):
        """Distances (N,) and indices (N,) of each point's nearest; none within `bound` gives
        distance inf and index len(xyz), as cKDTree's distance_upper_bound."""
        points = np.ascontiguousarray(points, np.float64)
        if not np.isfinite(points).all():  # pykdtree would answer them with garbage indices
            raise ValueError("nearest-point queries must be finite; got NaN or inf coordinates")
        return self._tree.query(points, 1, distance_upper_bound=None if bound == np.inf else bound)


class BoundedNearest(CellGrid):
    """Exact nearest-neighbour search within a fixed bound, by a grid of cells no smaller than
    the bound (service/cellgrid.py): the ICP steps ask only for pairs within their distance.
    The same answers as NearestPoint.query(points, bound), ties aside (a test)."""

    def __init__(self, xyz: np.ndarray, bound: float):
        if not bound > 0 or not np.isfinite(bound):
            raise ValueError(f"the bound must be positive and finite; got {bound}")
        super().__init__(xyz, bound)
        self.bound = self.radius

    def query(self, points: np.ndarray):
        """Distances (N,) and indices (N,) of each point's nearest within the bound; none gives
        distance inf and index len(xyz), as NearestPoint.query."""
        return self.nearest(points)


class ChamferScorer:
    """SCD d(X, R Y + p) for many candidate poses of one CAD model Y.

    The KD-tree is built once on Y in its own frame; each pose maps the query into the CAD frame
    instead (x' = R^T (x - p)), which leaves distances unchanged.
    SCD here is the mean distance from each query point to its nearest posed CAD point, in the
    caller's units (the paper sums squared distances; a mean distance reads as a length).
    """

    def __init__(self, cad_xyz: np.ndarray):
        self._tree = NearestPoint(cad_xyz)
        self._xyz = cad_xyz
        self._field: tuple[tuple[float, float], DistanceField] | None = None
        self._bounded: BoundedNearest | None = None  # the ICP steps' searches

    def nearest(self, query_xyz: np.ndarray, rot: np.ndarray, trans: np.ndarray, bound=np.inf):
        """Distances (N,) and CAD indices (N,) of each query point's nearest posed CAD point.
        Points with none within `bound` get distance inf (and index N): the search stops early,
        which is what makes ICP from a poor pose cheap."""
        in_cad_frame = (query_xyz - trans) @ rot
        if bound == np.inf:
            if self._bounded is None:
                return self._tree.query(in_cad_frame)
            # The ICP steps' grid first (most points of a fitted pose are that near), the
            # KD-tree for the rest: the same exact distances in about half the time.
            dist, idx = self._bounded.query(in_cad_frame)
            far = np.isinf(dist)
            if far.any():
                dist[far], idx[far] = self._tree.query(in_cad_frame[far])
            return dist, idx
        return self.bounded(bound).query(in_cad_frame)

    def bounded(self, bound: float) -> BoundedNearest:
        """The grid of the searches within `bound` (built on first use, then kept with the
        scorer; the ICP steps all ask for one bound)."""
        if self._bounded is None or self._bounded.bound != bound:
            self._bounded = BoundedNearest(self._tree.xyz, bound)  # shares the tree's points
        return self._bounded

    def scd(self, query_xyz: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> float:
        dist, _ = self.nearest(query_xyz, rot, trans)
        return float(np.mean(dist))

    def field(self, cell: float, truncate: float) -> "DistanceField":
        """This model's distance field (built on first use, then kept with the scorer)."""
        key = (cell, truncate)
        if self._field is None or self._field[0] != key:
            self._field = (key, DistanceField(self._xyz, self._tree, cell, truncate))
        return self._field[1]


class DistanceField:
    """The distance to the nearest CAD point, truncated, sampled on a regular grid around the
    model: the SCD of hundreds of poses at once by lookup, instead of a KD-tree search per point.

    A lookup reads the nearest grid node, so it is off by at most half a cell diagonal per point
    (the distance is 1-Lipschitz); that is enough to rank poses, and the exact SCD decides.
    Points beyond the grid, which covers the model plus `truncate`, count as `truncate`.
    """

    def __init__(self, cad_xyz: np.ndarray, tree: NearestPoint, cell: float, truncate: float):
        if cell <= 0 or truncate <= 0:
            raise ValueError(f"cell and truncate must be positive; got {cell}, {truncate}")
        self.cell, self.truncate = float(cell), float(truncate)
        self.origin = cad_xyz.min(axis=0) - truncate
        shape = np.ceil((cad_xyz.max(axis=0) + truncate - self.origin) / cell).astype(int) + 1
        axes = [self.origin[i] + cell * np.arange(shape[i]) for i in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        # Only nodes near a point can be nearer than `truncate` to one: a point within truncate
        # of a node has its own nearest node within truncate / cell + 1/2 cells of it on every
        # axis, so dilating the points' nearest nodes by that many (whole) cells keeps every
        # such node. The rest are `truncate` without a search (most of a table's box is empty).
        near = np.zeros(shape, bool)
        near[tuple(np.rint((cad_xyz - self.origin) / cell).astype(np.intp).T)] = True
        reach = int(np.floor(truncate / cell + 0.5 + 1e-9))  # (the margin: float rounding)
        near = ndimage.maximum_filter(near, size=2 * reach + 1, mode="constant").reshape(-1)
        dist = np.full(len(nodes), np.inf)
        dist[near], _ = tree.query(nodes[near], truncate)
        # float16: distances under `truncate` (a few voxels) keep 3 significant digits.
        self.grid = np.minimum(dist, truncate).astype(np.float16).reshape(*shape)
        # As the compiled lookup reads them: float16 bits, a float64 origin.
        self._bits, self._origin = self.grid.view(np.uint16), self.origin.astype(np.float64)

    def mean_distance(self, query_xyz: np.ndarray, rot: np.ndarray, trans: np.ndarray):
        """Truncated SCD (H,) of H poses rot (H, 3, 3), trans (H, 3) for query points (S, 3):
        one compiled pass (kernels.field_mean_distance), 20 x 24 poses of 256 points in a
        re-ranking."""
        return kernels.field_mean_distance(
            self._bits, self._origin, 1.0 / self.cell, self.truncate,
            np.ascontiguousarray(query_xyz, np.float64), np.ascontiguousarray(rot, np.float64),
            np.ascontiguousarray(trans, np.float64), kernels.HALF_TO_FLOAT,
        )  # fmt: skip

    @property
    def nbytes(self) -> int:
        return self.grid.nbytes
