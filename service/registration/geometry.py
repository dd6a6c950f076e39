"""Rigid-transform helpers shared by RANSAC, ICP and the tests.

Pose convention everywhere: ``query ≈ R @ cad + p`` (R, p place the CAD model in the query frame).
"""

import numpy as np


def kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid fit ``dst ≈ R @ src + p`` for batched point sets.

    src, dst: (..., M, 3). Returns R (..., 3, 3) with det +1 and p (..., 3).
    """
    src_mean = src.mean(axis=-2, keepdims=True)
    dst_mean = dst.mean(axis=-2, keepdims=True)
    cov = np.swapaxes(src - src_mean, -1, -2) @ (dst - dst_mean)
    u, _, vt = np.linalg.svd(cov)
    # Flip the last axis where the best orthogonal map is a reflection.
    sign = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
    sign = np.where(sign == 0, 1.0, sign)
    vt = vt.copy()
    vt[..., 2, :] *= sign[..., None]
    rot = np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)
    trans = dst_mean[..., 0, :] - np.einsum("...ij,...j->...i", rot, src_mean[..., 0, :])
    return rot, trans


def transform(xyz: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """``R @ x + p`` for every row of xyz (N, 3)."""
    return xyz @ rot.T + trans


def to_matrix(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """The 4x4 homogeneous matrix of (R, p)."""
    mat = np.eye(4)
    mat[:3, :3] = rot
    mat[:3, 3] = trans
    return mat


def rotation_error_deg(rot_a: np.ndarray, rot_b: np.ndarray) -> float:
    """Relative rotation error arccos((tr(Ra^T Rb) - 1) / 2) in degrees (the paper's RRE)."""
    cos = (np.trace(rot_a.T @ rot_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation drawn uniformly from SO(3) (normalised random quaternion)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_error_up_to_symmetry(
    rot_est: np.ndarray, rot_true: np.ndarray, symmetries: list[np.ndarray]
) -> float:
    """RRE against the nearest of the equally correct poses rot_true @ S, S mapping the CAD model
    onto itself (identity included), in degrees."""
    return min(rotation_error_deg(rot_est, rot_true @ s) for s in symmetries)
