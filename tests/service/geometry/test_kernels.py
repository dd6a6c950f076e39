"""The compiled rigid-fit kernels against their definitions, written out in plain numpy here."""

import numpy as np

from service.geometry import kernels
from service.geometry.rigid import random_rotation


def _correspondences(rng, m=400, inlier_fraction=0.5):
    src = rng.uniform(-1, 1, size=(m, 3))
    rot, trans = random_rotation(rng), rng.uniform(-1, 1, size=3)
    dst = src @ rot.T + trans + rng.normal(0, 0.01, size=src.shape)
    wrong = rng.random(m) > inlier_fraction
    dst[wrong] = rng.uniform(-1, 1, size=(wrong.sum(), 3)) + trans
    return src, dst


def test_pair_moments_fit_what_kabsch_fits_on_the_gathered_pairs():
    """RANSAC's refinement (fixed pairs, the identity index) and an ICP step (nearest indices,
    some points repeated, some left out) fit from the moments what kabsch fits on the pairs."""
    from service.geometry.rigid import kabsch, kabsch_from_moments

    rng = np.random.default_rng(5)
    src, dst = _correspondences(rng, m=500)
    for index in (np.arange(500), rng.integers(0, 500, size=500)):
        keep = rng.random(500) < 0.4
        n, src_mean, dst_mean, cov = kernels.pair_moments(src, dst, index, keep)
        s, d = src[index[keep]], dst[keep]
        assert n == keep.sum()
        np.testing.assert_allclose(src_mean, s.mean(0), atol=1e-12)
        np.testing.assert_allclose(cov, (s - s.mean(0)).T @ (d - d.mean(0)), atol=1e-10)
        fitted = kabsch_from_moments(src_mean, dst_mean, cov)
        for got, want in zip(fitted, kabsch(s, d), strict=True):
            np.testing.assert_allclose(got, want, atol=1e-10)
    assert kernels.pair_moments(src, dst, np.arange(500), np.zeros(500, bool))[0] == 0


def _kabsch_from_moments_numpy(src_mean, dst_mean, cov):
    """The numpy code kernels.kabsch_from_moments replaced."""
    u, _, vt = np.linalg.svd(cov)
    rot = vt.T @ u.T
    if np.linalg.det(rot) < 0:
        vt[2] = -vt[2]
        rot = vt.T @ u.T
    return rot, dst_mean - rot @ src_mean


def test_compiled_kabsch_from_moments_is_numpys_to_the_bit():
    rng = np.random.default_rng(8)
    covs = [rng.normal(size=(3, 3)) for _ in range(200)]
    covs.append(np.diag([1.0, 1.0, -1.0]))  # a reflection: the last axis flips
    covs.append(np.diag([2.0, 1.0, 0.0]))  # a planar set: rank 2
    for cov in covs:
        src_mean, dst_mean = rng.normal(size=3), rng.normal(size=3)
        got = kernels.kabsch_from_moments(src_mean, dst_mean, cov)
        want = _kabsch_from_moments_numpy(src_mean, dst_mean, cov.copy())
        for g, w in zip(got, want, strict=True):
            assert np.array_equal(g, w)
        assert np.linalg.det(got[0]) > 0


def _random_up(rng) -> np.ndarray:
    up = rng.normal(size=3)
    return up / np.linalg.norm(up)


def test_the_compiled_yaw_fit_is_kabsch_about_axis():
    """YawFit (the yaw from the moments, compiled) against kabsch_about_axis on the points, for
    arbitrary up axes (the CAD models' own and its opposite among them), one point set and
    batches of 3-point samples."""
    from service.geometry.rigid import UP, YawFit, kabsch_about_axis

    rng = np.random.default_rng(9)
    ups = [UP, -UP, np.array([1.0, 0.0, 0.0])] + [_random_up(rng) for _ in range(60)]
    for up in ups:
        fit = YawFit(up)
        src, dst = _correspondences(rng, m=int(rng.integers(3, 300)))
        tri_src, tri_dst = rng.normal(size=(40, 3, 3)), rng.normal(size=(40, 3, 3))
        for s, d in ((src, dst), (tri_src, tri_dst)):
            got, want = fit(s, d), kabsch_about_axis(s, d, up)
            for g, w in zip(got, want, strict=True):
                np.testing.assert_allclose(g, w, rtol=0, atol=1e-12)
            np.testing.assert_allclose(got[0] @ UP, np.broadcast_to(up, got[0][..., 0].shape),
                                       rtol=0, atol=1e-12)  # fmt: skip


def test_fit_from_moments_is_kabsch_without_a_frame_and_the_yaw_fit_with_one():
    from service.geometry.rigid import YawFit, kabsch_about_axis

    rng = np.random.default_rng(10)
    src, dst = _correspondences(rng, m=300)
    keep = rng.random(300) < 0.5
    _, src_mean, dst_mean, cov = kernels.pair_moments(src, dst, np.arange(300), keep)
    rigid = kernels.fit_from_moments(src_mean, dst_mean, cov, np.zeros((0, 3)))
    for g, w in zip(rigid, kernels.kabsch_from_moments(src_mean, dst_mean, cov), strict=True):
        assert np.array_equal(g, w)
    up = _random_up(rng)
    yaw = kernels.fit_from_moments(src_mean, dst_mean, cov, YawFit(up).frame)
    for g, w in zip(yaw, kabsch_about_axis(src[keep], dst[keep], up), strict=True):
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-12)
