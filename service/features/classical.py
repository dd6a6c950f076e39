"""The classical feature backend: FPFH local features and a rotation-invariant shape descriptor.

This is our baseline and the extractor of the walking skeleton; the learned encoder implements the
same FeatureExtractor interface. All radii are in voxel units, as in Open3D's examples.
"""

import numpy as np

from service.errors import InvalidPointCloud
from service.features.base import MIN_VOXELS, Features
from service.pointcloud.voxels import voxel_downsample

# Shape-distribution bins, in canonical units (objects with a bounding-box diagonal of about 1).
_D2_BINS = np.linspace(0.0, 1.2, 25)
_RADIAL_BINS = np.linspace(0.0, 0.7, 15)
_D2_PAIRS = 20_000


def _fpfh(xyz: np.ndarray, voxel: float, normal_radius: float, feature_radius: float) -> np.ndarray:
    """FPFH (N, 33) of xyz (N, 3), normals oriented away from the centroid."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    search = o3d.geometry.KDTreeSearchParamHybrid
    pcd.estimate_normals(search(radius=normal_radius * voxel, max_nn=30))
    # Open3D leaves the normal sign arbitrary; FPFH depends on it. Pointing every normal away
    # from the centroid is a choice that rotates with the object, so features stay invariant.
    normals = np.asarray(pcd.normals)
    outward = np.einsum("ij,ij->i", normals, xyz - xyz.mean(0)) < 0
    normals[outward] *= -1
    pcd.normals = o3d.utility.Vector3dVector(normals)
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(  # type: ignore[call-arg]
        pcd, search(radius=feature_radius * voxel, max_nn=100)
    )
    return np.asarray(fpfh.data).T.astype(np.float32)


def _histogram(values: np.ndarray, bins: np.ndarray) -> np.ndarray:
    """Normalised counts of values in the equal-width bins (edges `bins`, a linspace), the
    outliers in the end bins. By bin count and range: numpy then bins by arithmetic (and
    corrects it to the same edges) instead of a binary search per value."""
    clipped = np.clip(values, bins[0], bins[-1] - 1e-9)
    hist, _ = np.histogram(clipped, bins=len(bins) - 1, range=(bins[0], bins[-1]))
    return hist / max(hist.sum(), 1)


def shape_distribution(xyz: np.ndarray) -> np.ndarray:
    """Rotation- and translation-invariant distributions of one cloud (float32, SHAPE_DIM).

    D2 shape distribution (distances between random point pairs), the distribution of distances to
    the centroid, and the principal extents (sqrt of PCA eigenvalues). Deterministic: the point
    pairs come from a fixed seed.
    """
    rng = np.random.default_rng(0)
    i, j = rng.integers(0, len(xyz), size=(2, _D2_PAIRS))
    gap = np.take(xyz, i, axis=0) - np.take(xyz, j, axis=0)  # np.take: a fifth of xyz[i]'s time
    d2 = _histogram(np.sqrt(np.einsum("ij,ij->i", gap, gap)), _D2_BINS)
    centred = xyz - xyz.mean(0)
    radial = _histogram(np.linalg.norm(centred, axis=1), _RADIAL_BINS)
    extents = np.sqrt(np.maximum(np.linalg.eigvalsh(np.cov(centred.T))[::-1], 0.0))
    return np.concatenate([2.0 * d2, radial, extents]).astype(np.float32)


SHAPE_DIM = len(_D2_BINS) - 1 + len(_RADIAL_BINS) - 1 + 3


def shape_descriptor(xyz: np.ndarray, local: np.ndarray) -> np.ndarray:
    """`shape_distribution` and the mean local feature (a bag of FPFH words), float32."""
    bag = local.mean(0) / max(float(local.mean(0).sum()), 1e-9)
    return np.concatenate([shape_distribution(xyz), bag]).astype(np.float32)


class ClassicalExtractor:
    """FPFH (Rusu et al. 2009) on a voxel grid, plus `shape_descriptor` as the global feature."""

    name = "classical-fpfh"
    version = "1"

    def __init__(
        self, voxel_size: float = 0.03, normal_radius: float = 2.0, feature_radius: float = 5.0
    ):
        if voxel_size <= 0 or normal_radius <= 0 or feature_radius <= 0:
            raise ValueError("voxel_size and the FPFH radii must be positive")
        self.voxel_size = voxel_size
        self.normal_radius = normal_radius
        self.feature_radius = feature_radius

    def extract(self, xyz: np.ndarray) -> Features:
        points = voxel_downsample(xyz, self.voxel_size)
        if len(points) < MIN_VOXELS:
            raise InvalidPointCloud(
                f"points occupy only {len(points)} voxels of size {self.voxel_size}; at least "
                f"{MIN_VOXELS} are needed (is the cloud in the CAD models' units?)"
            )
        local = _fpfh(points, self.voxel_size, self.normal_radius, self.feature_radius)
        return Features(points, local, shape_descriptor(points, local))

    def describe(self) -> dict:
        return {
            "name": self.name,
            "version": self.version,
            "voxel_size": self.voxel_size,
            "normal_radius_voxels": self.normal_radius,
            "feature_radius_voxels": self.feature_radius,
            "local_dim": 33,
            "global_dim": SHAPE_DIM + 33,
        }
