"""Query clouds as a sensor sees them: a random rigid pose, and partial noisy views by hidden-point
removal (the evaluation's queries, and the demo scans of GET /demo/scan).

Pose convention as everywhere: ``query ≈ R @ canonical + p``. All randomness comes from the
caller's numpy Generator, so a fixed seed gives the same queries on every run.
"""

import numpy as np

from service.geometry.rigid import random_rotation

# Viewpoints: elevation above the horizon (degrees, y up) and distance from the centre (diagonals).
ELEVATION_DEG = (0.0, 60.0)
DISTANCE_DIAGONALS = 2.0
MIN_VISIBLE = 0.15  # of the points; a view that shows less is drawn again
VIEW_TRIES = 10


def diagonal(xyz: np.ndarray) -> float:
    return float(np.linalg.norm(xyz.max(0) - xyz.min(0)))


def subsample(xyz: np.ndarray, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """At most n_points rows of xyz, drawn without replacement."""
    if len(xyz) <= n_points:
        return xyz
    return xyz[np.sort(rng.choice(len(xyz), n_points, replace=False))]


def random_pose(rng: np.random.Generator, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """R uniform on SO(3) and p uniform in [-scale/2, scale/2]^3."""
    return random_rotation(rng), rng.uniform(-0.5, 0.5, size=3) * scale


def viewpoint(xyz: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A camera position around the shape, above the horizon: random azimuth and elevation."""
    azimuth = rng.uniform(0.0, 2 * np.pi)
    elevation = np.radians(rng.uniform(*ELEVATION_DEG))
    direction = np.array(
        [
            np.cos(elevation) * np.cos(azimuth),
            np.sin(elevation),
            np.cos(elevation) * np.sin(azimuth),
        ]
    )
    centre = (xyz.max(0) + xyz.min(0)) / 2
    return centre + DISTANCE_DIAGONALS * diagonal(xyz) * direction


def visible(xyz: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """Indices of the points of xyz (N, 3) seen from camera (3,): Open3D's hidden-point removal
    (Katz et al. 2007), with the radius of its example (100 x the cloud's diameter)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    _, idx = pcd.hidden_point_removal(camera.astype(np.float64), 100.0 * diagonal(xyz))
    return np.sort(np.asarray(idx, dtype=np.int64))


def partial_view(
    xyz: np.ndarray, rng: np.random.Generator, noise: float, n_points: int
) -> np.ndarray:
    """The points of canonical xyz (N, 3) seen from a random viewpoint, plus Gaussian noise of
    std `noise` x the shape's diagonal, at most n_points of them (float32, canonical frame)."""
    for _ in range(VIEW_TRIES):
        idx = visible(xyz, viewpoint(xyz, rng))
        if len(idx) >= MIN_VISIBLE * len(xyz):
            break
    seen = subsample(xyz[idx], n_points, rng).astype(np.float64)
    seen += rng.normal(scale=noise * diagonal(xyz), size=seen.shape)
    return seen.astype(np.float32)


def posed(xyz: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """``R @ x + p`` for every row, float32."""
    return (xyz.astype(np.float64) @ rot.T + trans).astype(np.float32)
