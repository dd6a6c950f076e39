"""The classical baseline: Open3D FPFH + RANSAC on feature matches, exactly as in Open3D's
global-registration example (voxel grid, normals, FPFH, 3-point RANSAC with two checkers).

Radii and thresholds are in voxel units, as in the example; pose convention ``query ≈ R @ cad + p``.
"""

import numpy as np


def _preprocess(xyz: np.ndarray, voxel: float, normal_radius: float, feature_radius: float):
    """Open3D cloud of xyz (N, 3) downsampled to `voxel`, with normals and its FPFH features."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, dtype=np.float64)))
    pcd = pcd.voxel_down_sample(voxel)
    search = o3d.geometry.KDTreeSearchParamHybrid
    pcd.estimate_normals(search(radius=normal_radius * voxel, max_nn=30))
    # Open3D 0.20's stubs call `indices` required; it defaults to every point at run time.
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(  # type: ignore[call-arg]
        pcd, search(radius=feature_radius * voxel, max_nn=100)
    )
    return pcd, fpfh


def register_open3d(
    query_xyz: np.ndarray,
    cad_xyz: np.ndarray,
    *,
    voxel: float = 0.03,
    normal_radius_voxels: float = 2.0,
    feature_radius_voxels: float = 5.0,
    distance_voxels: float = 1.5,
    edge_similarity: float = 0.9,
    max_iterations: int = 100_000,
    confidence: float = 0.999,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Pose of the CAD cloud in the query frame, ``query ≈ R @ cad + p``.

    query_xyz (N, 3) and cad_xyz (M, 3) in the same units as `voxel`. Returns R (3, 3), p (3,)
    and the number of RANSAC inliers (0 when RANSAC found nothing; R, p are then Open3D's
    identity, so judge success by the inlier count, not by the pose).
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    radii = (voxel, normal_radius_voxels, feature_radius_voxels)
    # Source = CAD, target = query: Open3D's transformation maps source onto target.
    cad, cad_fpfh = _preprocess(cad_xyz, *radii)
    query, query_fpfh = _preprocess(query_xyz, *radii)
    distance = distance_voxels * voxel
    result = reg.registration_ransac_based_on_feature_matching(
        cad,
        query,
        cad_fpfh,
        query_fpfh,
        mutual_filter=False,
        max_correspondence_distance=distance,
        estimation_method=reg.TransformationEstimationPointToPoint(False),
        ransac_n=3,
        checkers=[
            reg.CorrespondenceCheckerBasedOnEdgeLength(edge_similarity),
            reg.CorrespondenceCheckerBasedOnDistance(distance),
        ],
        criteria=reg.RANSACConvergenceCriteria(max_iteration=max_iterations, confidence=confidence),
    )
    mat = np.asarray(result.transformation)
    return mat[:3, :3].copy(), mat[:3, 3].copy(), len(result.correspondence_set)
