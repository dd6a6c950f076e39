"""The feature-extractor interface that every backend (classical FPFH now, learned ONNX later)
implements, and the features it returns."""

from dataclasses import dataclass
from typing import Protocol

import numpy as np

# Below this many occupied voxels, neither local features nor RANSAC have anything to work with.
MIN_VOXELS = 16


@dataclass(frozen=True)
class Features:
    """Features of one point cloud, at the extractor's own resolution.

    xyz (N, 3) float32: the (voxel-downsampled) points the features belong to, input units.
    local (N, C) float32: one local feature per point, row i belongs to xyz[i].
    global_ (D,) float32: one rotation-invariant shape descriptor for retrieval.
    """

    xyz: np.ndarray
    local: np.ndarray
    global_: np.ndarray


class FeatureExtractor(Protocol):
    """Point cloud in, features out. Implementations are thread-safe and hold no request state."""

    name: str  # recorded in the index; the service refuses an index built by another extractor
    version: str
    voxel_size: float  # input units

    def extract(self, xyz: np.ndarray) -> Features:
        """Features of xyz (N, 3) float32, N >= a few dozen points."""
        ...

    def describe(self) -> dict:
        """Identity and parameters, as stored in the index metadata."""
        ...


# The object size every extractor is built for: ShapeNet's normalisation, a bounding-box diagonal
# of 1 (the paper's voxel of 0.03 is relative to it). Catalogs in other units are scaled to it.
CANONICAL_DIAGONAL = 1.0


def bbox_diagonal(xyz: np.ndarray) -> float:
    """Length of the axis-aligned bounding-box diagonal of xyz (N, 3), in xyz's units."""
    return float(np.linalg.norm(xyz.max(axis=0) - xyz.min(axis=0)))


def category_scale(clouds: list[np.ndarray]) -> float:
    """Caller units per canonical unit for a catalog: its median model diagonal over the
    canonical one. One factor for the whole category keeps the models' relative sizes."""
    scale = float(np.median([bbox_diagonal(c) for c in clouds])) / CANONICAL_DIAGONAL
    if not scale > 0:
        raise ValueError("the CAD models have no extent (every point at one spot)")
    return scale
