import numpy as np
import pytest

from bench.baselines.open3d_fpfh import register_open3d
from model.shapes import generate
from service.geometry.rigid import random_rotation, rotation_error_up_to_symmetry

# Open3D's RANSAC alone (no ICP polish) is only as precise as its 1.5-voxel inlier threshold:
# 0.045 at a lever arm of about 0.5 is about 5 degrees. Over 15 random poses x 4 seeds of this
# chair, 58 of 60 runs came within 10.4 deg / 0.041 and about 60% within 5 deg; the other two
# flipped the chair (89 and 179 deg). So the firm assertion is a coarse pose, on poses where
# seed 0 is not one of those flips (at a seed, the result repeats up to rounding).
MAX_RRE_DEG = 12.0
MAX_TRANSLATION = 0.05


@pytest.fixture(scope="module")
def chair():
    return generate("chair", 1)


@pytest.mark.parametrize("pose_seed", [0, 1, 2])
def test_open3d_baseline_recovers_a_coarse_pose_of_a_resampled_chair(chair, pose_seed):
    rng = np.random.default_rng(pose_seed)
    rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, size=3)
    cad = chair.sample(5000, seed=1)
    # Another sampling of the surface: no query point coincides with a CAD point.
    query = chair.sample(5000, seed=1001) @ rot.T + trans
    rot_est, trans_est, n_inliers = register_open3d(query, cad, seed=0)
    assert rot_est.shape == (3, 3) and trans_est.shape == (3,)
    assert n_inliers > 500  # of about 900 occupied voxels: the surfaces overlap
    assert rotation_error_up_to_symmetry(rot_est, rot, chair.rotations_about_up()) < MAX_RRE_DEG
    assert np.linalg.norm(trans_est - trans) < MAX_TRANSLATION


def test_open3d_baseline_repeats_a_seed_to_within_its_precision(chair):
    # Not bit for bit: Open3D's RANSAC runs on OpenMP threads, and on a busy machine repeats of
    # one seed return different hypotheses with the same or nearly the same inliers. 5 of 8
    # repeats once gave a pose that was not bit-identical (the same 839 inliers), and a
    # run beside other jobs once gave two poses 2.6 deg apart with equal inlier counts.
    # What holds is the pose to within RANSAC's own precision (about 5 deg, the module note).
    cad = chair.sample(3000, seed=1)
    query = chair.sample(3000, seed=2) @ random_rotation(np.random.default_rng(5)).T
    a, b = (register_open3d(query, cad, seed=3, max_iterations=20_000) for _ in range(2))
    assert abs(a[2] - b[2]) <= 0.02 * max(a[2], b[2])
    assert rotation_error_up_to_symmetry(a[0], b[0], [np.eye(3)]) < 5.0
    assert np.linalg.norm(a[1] - b[1]) < 0.045


@pytest.mark.parametrize("pose_seed", [0, 1])
def test_icp_polishes_ransacs_pose_to_well_under_its_inlier_threshold(chair, pose_seed):
    # The tutorial's pipeline: RANSAC within 1.5 voxels (about 5 deg), then point-to-point ICP
    # (20 iterations, pairs within 2 voxels, as ours) on the same downsampled clouds.
    rng = np.random.default_rng(pose_seed)
    rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, size=3)
    cad, query = chair.sample(5000, seed=1), chair.sample(5000, seed=1001) @ rot.T + trans
    rot_est, trans_est, _ = register_open3d(query, cad, seed=0, icp_iterations=20)
    assert rotation_error_up_to_symmetry(rot_est, rot, chair.rotations_about_up()) < 2.0
    assert np.linalg.norm(trans_est - trans) < 0.01


def test_fgr_gives_a_pose_and_icp_polishes_it(chair):
    rng = np.random.default_rng(3)
    rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, size=3)
    cad, query = chair.sample(5000, seed=1), chair.sample(5000, seed=1001) @ rot.T + trans
    rot_fgr, _, kept = register_open3d(query, cad, solver="fgr")
    assert kept >= 3 and np.allclose(rot_fgr @ rot_fgr.T, np.eye(3), atol=1e-6)
    rot_icp, trans_icp, _ = register_open3d(query, cad, solver="fgr", icp_iterations=20)
    # FGR on the same resampled chair lands near enough for ICP to finish the job.
    err = rotation_error_up_to_symmetry(rot_icp, rot, chair.rotations_about_up())
    assert err < 2.0 and np.linalg.norm(trans_icp - trans) < 0.01


def test_an_unknown_solver_is_refused(chair):
    xyz = chair.sample(500, seed=0)
    with pytest.raises(ValueError, match="unknown solver 'icp'; choose from ransac, fgr"):
        register_open3d(xyz, xyz, solver="icp")
