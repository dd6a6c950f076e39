"""Rigid-transform helpers shared by RANSAC, ICP and the tests.

Pose convention everywhere: ``query ≈ R @ cad + p`` (R, p place the CAD model in the query frame).
"""

from dataclasses import dataclass, field

import numpy as np

from service.geometry import kernels


def kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid fit ``dst ≈ R @ src + p`` for batched point sets.

    src, dst: (..., M, 3). Returns R (..., 3, 3) with det +1 and p (..., 3).
    """
    if src.ndim == 2:
        return _kabsch_one(src, dst)
    if src.ndim == 3 and src.shape[1] == 3:
        return _kabsch_triangles(src, dst)
    return _kabsch_svd(src, dst)


def _kabsch_svd(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """kabsch by the SVD of each covariance (numpy solves them one LAPACK call at a time)."""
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


def _kabsch_one(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """kabsch for one point set (M, 3), with a fifth of the batched path's overhead, which is
    what an ICP or RANSAC-refinement step costs at these sizes. The means are matrix products
    (10x faster than a strided sum) and the covariance is sum(s d^T) - M mean_s mean_d^T."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    n = len(src)
    weights = np.full(n, 1.0 / n)
    src_mean, dst_mean = weights @ src, weights @ dst
    cov = src.T @ dst - n * np.outer(src_mean, dst_mean)
    return kabsch_from_moments(src_mean, dst_mean, cov)


def kabsch_from_moments(src_mean: np.ndarray, dst_mean: np.ndarray, cov: np.ndarray):
    """kabsch's R, p from the two point sets' means (3,) and cross-covariance
    sum (s - s̄)(d - d̄)^T (3, 3): the SVD of cov, with the last axis flipped where the best
    orthogonal map is a reflection (compiled: kernels.kabsch_from_moments)."""
    return kernels.kabsch_from_moments(
        np.ascontiguousarray(src_mean, np.float64), np.ascontiguousarray(dst_mean, np.float64),
        np.ascontiguousarray(cov, np.float64),
    )  # fmt: skip


def _kabsch_triangles(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """kabsch for many 3-point sets (n, 3, 3) in closed form: RANSAC's minimal samples, whose
    batched SVD was a third of its time (numpy calls LAPACK once per 3x3 matrix).

    Three centred points span a plane, so the covariance has rank 2, and the least-squares
    rotation maps the source triangle's plane onto the destination's (no rotation out of it can
    add to trace(R H), whose third singular value is 0): with orthonormal frames (e1 along an
    edge, e3 the normal) of the two triangles, R = F_dst Rz(theta) F_src^T, theta the 2-D
    Procrustes angle of the in-plane coordinates (kernels.fit_triangles, compiled). The same
    rotation as the SVD's, to rounding (a test); collinear triples, whose pose is not defined,
    go to the SVD.
    """
    src = np.ascontiguousarray(src, np.float64)
    dst = np.ascontiguousarray(dst, np.float64)
    rot, trans, degenerate = kernels.fit_triangles(src, dst)
    if degenerate.any():
        rot[degenerate], trans[degenerate] = _kabsch_svd(src[degenerate], dst[degenerate])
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


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotation_about(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotations (..., 3, 3) by angle (...,) radians about one unit axis (3,) (Rodrigues)."""
    k = _skew(axis)
    a = np.asarray(angle)[..., None, None]
    return np.eye(3) + np.sin(a) * k + (1.0 - np.cos(a)) * (k @ k)


def rotation_between(u_from: np.ndarray, u_to: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector u_from onto unit vector u_to."""
    axis = np.cross(u_from, u_to)
    sin, cos = np.linalg.norm(axis), float(np.dot(u_from, u_to))
    if sin < 1e-9:
        if cos > 0:
            return np.eye(3)
        # Opposite vectors: half a turn about any axis perpendicular to them.
        helper = np.eye(3)[np.argmin(np.abs(u_from))]
        perp = np.cross(u_from, helper)
        return rotation_about(perp / np.linalg.norm(perp), np.pi)
    return rotation_about(axis / sin, np.arctan2(sin, cos))


UP = np.array([0.0, 1.0, 0.0])  # the CAD models' up axis (category-canonical pose, y up)


def kabsch_about_axis(src: np.ndarray, dst: np.ndarray, up: np.ndarray):
    """Least-squares ``dst ≈ R @ src + p`` with R @ UP = up: a yaw about `up` only (4-DoF).

    src, dst: (..., M, 3); up: (3,) unit vector in the dst frame. Returns R (..., 3, 3), p (..., 3).
    """
    tilt = rotation_between(UP, up)
    s = src @ tilt.T
    s_mean, d_mean = s.mean(axis=-2), dst.mean(axis=-2)
    sc, dc = s - s_mean[..., None, :], dst - d_mean[..., None, :]
    a = np.cross(up, np.eye(3)[np.argmin(np.abs(up))])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)  # (a, b, up) is right-handed, so +angle turns a towards b
    sx, sy, dx, dy = sc @ a, sc @ b, dc @ a, dc @ b
    angle = np.arctan2((sx * dy - sy * dx).sum(-1), (sx * dx + sy * dy).sum(-1))
    rot = rotation_about(up, angle) @ tilt
    trans = d_mean - np.einsum("...ij,...j->...i", rotation_about(up, angle), s_mean)
    return rot, trans


@dataclass(frozen=True, eq=False)
class YawFit:
    """The yaw-only fit about `up` (kabsch_about_axis) as an object the compiled stages dispatch
    on (RANSAC's refinement and the ICP loop run it from the pairs' moments, like kabsch), and
    callable as kabsch_about_axis(src, dst, up) for everyone else.

    up: (3,) unit vector in the dst frame. frame: (6, 3) rows tilt (3, 3) = rotation_between(UP,
    up), then a, b, up: the right-handed basis kabsch_about_axis measures the yaw in.
    """

    up: np.ndarray
    frame: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        up = np.array(self.up, np.float64).reshape(3)
        a = np.cross(up, np.eye(3)[np.argmin(np.abs(up))])
        a /= np.linalg.norm(a)
        frame = np.vstack([rotation_between(UP, up), a, np.cross(up, a), up])
        up.flags.writeable = False  # (frame stays writeable: the kernels take it so typed)
        object.__setattr__(self, "up", up)
        object.__setattr__(self, "frame", np.ascontiguousarray(frame))

    def __call__(self, src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """kabsch_about_axis(src, dst, up) for src, dst (M, 3) or (n, M, 3), compiled (from the
        moments: kernels.yaw_from_moments, the same fit to rounding, a test)."""
        src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
        if src.ndim == 2:
            src, dst = src[None], dst[None]
            rot, trans = kernels.fit_yaw_batched(
                np.ascontiguousarray(src), np.ascontiguousarray(dst), self.frame
            )
            return rot[0], trans[0]
        if src.ndim == 3:
            return kernels.fit_yaw_batched(
                np.ascontiguousarray(src), np.ascontiguousarray(dst), self.frame
            )
        return kabsch_about_axis(src, dst, self.up)


def principal_frame(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (3,) and principal axes (3, 3), as columns, largest variance first."""
    xyz = np.asarray(xyz, np.float64)
    centre = xyz.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((xyz - centre).T))
    return centre, vecs[:, ::-1]


def _axis_maps() -> np.ndarray:
    """(24, 3, 3) signed permutations S: CAD axis perm[i] -> query axis i, flipped by signs[i]
    (two or none flipped, so that det S = det of the permutation)."""
    maps = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        for signs in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)):
            maps.append(np.diag(signs) @ np.eye(3)[list(perm)])
    return np.stack(maps)


_AXIS_MAPS = _axis_maps()
_FLIP_LAST = np.diag([1.0, 1.0, -1.0])


def principal_axes_poses(
    query_xyz: np.ndarray, cad_xyz: np.ndarray, query_frame=None, cad_frame=None
):
    """The 24 poses ``query ≈ R @ cad + p`` that map the CAD model's principal axes onto the
    query's (any order, any signs, det +1) and its centroid onto the query's.

    Feature-free pose hypotheses: instances of one category have similar principal axes, so for
    a full view one of these is often near the truth (to be verified and refined; for a partial
    view the query's axes and centroid are biased). query_frame, cad_frame: their
    `principal_frame`s, when the caller has them already. Returns R (24, 3, 3), p (24, 3).
    """
    q_centre, q_axes = principal_frame(query_xyz) if query_frame is None else query_frame
    c_centre, c_axes = principal_frame(cad_xyz) if cad_frame is None else cad_frame
    rots = q_axes @ _AXIS_MAPS @ c_axes.T
    # Where the two frames differ in handedness, flip the last query axis too: R stays a rotation.
    flip = np.linalg.det(rots) < 0
    rots[flip] = q_axes @ _FLIP_LAST @ _AXIS_MAPS[flip] @ c_axes.T
    return rots, q_centre - rots @ c_centre


def swept_about_axes(rot, trans, centre, axes, steps: int):
    """The poses rot (H, 3, 3), trans (H, 3) turned about each axis (columns of axes, through
    centre) by the angles between the principal-axes poses' quarter turns: k x 90 / steps deg,
    k = +-1 .. steps - 1. For a shape whose principal axes are near-degenerate (a square or
    round table top) the 24 poses fix its yaw arbitrarily; the sweep fills the gaps.
    Returns (H x 3 x 2(steps - 1), 3, 3) and (.., 3); none when steps <= 1."""
    ks = [k for k in range(1, steps) for k in (k, -k)]
    angles = np.radians(90.0 / max(steps, 1) * np.array(ks, np.float64))
    turns = np.concatenate([rotation_about(axes[:, i], angles) for i in range(3)])  # (T, 3, 3)
    if not len(turns):
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    new_rot = np.einsum("tij,hjk->thik", turns, rot).reshape(-1, 3, 3)
    # The centre stays put: p' = c + T (p - c).
    new_trans = centre + np.einsum("tij,hj->thi", turns, trans - centre).reshape(-1, 3)
    return new_rot, new_trans


def yaw_poses(query_xyz: np.ndarray, cad_xyz: np.ndarray, up: np.ndarray, yaws: int):
    """`yaws` evenly spaced turns about `up` of the CAD model stood upright (its +y along up),
    each mapping its centroid onto the query's: the feature-free hypotheses of a 4-DoF search,
    as principal_axes_poses are of a 6-DoF one. Returns R (yaws, 3, 3), p (yaws, 3)."""
    tilt = rotation_between(UP, up)
    rots = rotation_about(up, np.arange(yaws) * (2 * np.pi / max(yaws, 1))) @ tilt
    centre = np.asarray(query_xyz, np.float64).mean(axis=0)
    return rots, centre - rots @ np.asarray(cad_xyz, np.float64).mean(axis=0)
