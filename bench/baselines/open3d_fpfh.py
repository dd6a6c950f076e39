"""The classical baselines, as in Open3D's global-registration tutorial: voxel grid, normals,
FPFH, then 3-point RANSAC on the feature matches (two checkers) or fast global registration
(FGR, Zhou et al. 2016), each optionally polished by point-to-point ICP, the tutorial's
"local refinement" and the pipeline a user would run.

Radii and thresholds are in voxel units, as in the tutorial; pose convention
``query ≈ R @ cad + p``.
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


SOLVERS = ("ransac", "fgr")


def register_open3d(
    query_xyz: np.ndarray,
    cad_xyz: np.ndarray,
    *,
    solver: str = "ransac",
    voxel: float = 0.03,
    normal_radius_voxels: float = 2.0,
    feature_radius_voxels: float = 5.0,
    distance_voxels: float = 1.5,
    fgr_distance_voxels: float = 0.5,
    edge_similarity: float = 0.9,
    max_iterations: int = 100_000,
    confidence: float = 0.999,
    icp_iterations: int = 0,
    icp_reach_voxels: float = 2.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Pose of the CAD cloud in the query frame, ``query ≈ R @ cad + p``.

    query_xyz (N, 3) and cad_xyz (M, 3) in the same units as `voxel`. solver: "ransac" (the
    tutorial's RANSAC, max_iterations, inlier distance distance_voxels) or "fgr" (its fast
    global registration, correspondence distance fgr_distance_voxels, the tutorial's 0.5).
    icp_iterations > 0: then point-to-point ICP on the two downsampled clouds, at most that many
    iterations with pairs up to icp_reach_voxels apart (ours polishes with 20 and 2 voxels).
    Returns R (3, 3), p (3,) and the number of correspondences the global step kept (0 when it
    found nothing; R, p are then Open3D's identity, so judge success by the count, not by the
    pose; ICP does not run then).
    """
    import open3d as o3d

    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; choose from {', '.join(SOLVERS)}")
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    radii = (voxel, normal_radius_voxels, feature_radius_voxels)
    # Source = CAD, target = query: Open3D's transformation maps source onto target.
    cad, cad_fpfh = _preprocess(cad_xyz, *radii)
    query, query_fpfh = _preprocess(query_xyz, *radii)
    if solver == "ransac":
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
            criteria=reg.RANSACConvergenceCriteria(
                max_iteration=max_iterations, confidence=confidence
            ),
        )
    else:
        option = reg.FastGlobalRegistrationOption(
            maximum_correspondence_distance=fgr_distance_voxels * voxel
        )
        result = reg.registration_fgr_based_on_feature_matching(
            cad, query, cad_fpfh, query_fpfh, option
        )
    mat, kept = np.asarray(result.transformation), len(result.correspondence_set)
    if icp_iterations > 0 and kept >= 3:
        mat = np.asarray(
            reg.registration_icp(
                cad,
                query,
                icp_reach_voxels * voxel,
                mat,
                reg.TransformationEstimationPointToPoint(False),
                reg.ICPConvergenceCriteria(max_iteration=icp_iterations),
            ).transformation
        )
    return mat[:3, :3].copy(), mat[:3, 3].copy(), kept
