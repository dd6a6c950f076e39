"""Single-direction Chamfer distance (SCD), the score that picks the best pose."""

import numpy as np
from scipy.spatial import cKDTree


class ChamferScorer:
    """SCD d(X, R Y + p) for many candidate poses of one CAD model Y.

    The KD-tree is built once on Y in its own frame; each pose maps the query into the CAD frame
    instead (x' = R^T (x - p)), which leaves distances unchanged.
    SCD here is the mean distance from each query point to its nearest posed CAD point, in the
    caller's units (the paper sums squared distances; a mean distance reads as a length).
    """

    def __init__(self, cad_xyz: np.ndarray):
        self._tree = cKDTree(cad_xyz)

    def nearest(self, query_xyz: np.ndarray, rot: np.ndarray, trans: np.ndarray):
        """Distances (N,) and CAD indices (N,) of each query point's nearest posed CAD point."""
        in_cad_frame = (query_xyz - trans) @ rot
        return self._tree.query(in_cad_frame, k=1)

    def scd(self, query_xyz: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> float:
        dist, _ = self.nearest(query_xyz, rot, trans)
        return float(np.mean(dist))
