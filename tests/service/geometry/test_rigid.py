"""Rigid fits and poses (service/geometry/rigid.py): kabsch's paths agree, the constrained and
feature-free poses are what they say."""

import numpy as np
import pytest

from service.geometry.rigid import (
    UP,
    kabsch,
    principal_axes_poses,
    principal_frame,
    random_rotation,
    rotation_about,
    rotation_between,
    rotation_error_deg,
    swept_about_axes,
    yaw_poses,
)


def test_kabsch_recovers_an_exact_pose_in_batches():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(4, 10, 3))
    rots = np.stack([random_rotation(rng) for _ in range(4)])
    trans = rng.normal(size=(4, 3))
    dst = np.einsum("bij,bnj->bni", rots, src) + trans[:, None]
    got_r, got_t = kabsch(src, dst)
    np.testing.assert_allclose(got_r, rots, atol=1e-9)
    np.testing.assert_allclose(got_t, trans, atol=1e-9)
    assert np.allclose(np.linalg.det(got_r), 1.0)


@pytest.mark.parametrize("n", [3, 4, 50, 2000])
def test_one_point_set_is_fitted_as_the_batched_path_fits_it(n):
    # The single-set fast path (ICP, RANSAC refinement) computes the covariance differently;
    # the fit must be the batched one's, reflections and float32 inputs included.
    rng = np.random.default_rng(n)
    for trial in range(50):
        src = rng.normal(size=(n, 3)) * rng.uniform(0.01, 1.0) + rng.normal(size=3)
        dst = src @ random_rotation(rng).T + rng.normal(size=3)
        dst += rng.normal(0, rng.uniform(0, 0.3), size=dst.shape)
        if trial % 3 == 0:
            dst = -dst  # the best orthogonal map is a reflection
        if trial % 2 == 0:
            src = src.astype(np.float32)
        rot, trans = kabsch(src, dst)
        batched_rot, batched_trans = kabsch(src[None].astype(np.float64), dst[None])
        np.testing.assert_allclose(rot, batched_rot[0], atol=1e-8)
        np.testing.assert_allclose(trans, batched_trans[0], atol=1e-8)
        assert np.linalg.det(rot) == pytest.approx(1.0)


def test_minimal_samples_are_fitted_in_closed_form_as_the_svd_fits_them():
    # RANSAC's 3-point fits are solved in closed form; they must be the SVD's least-squares
    # rotations: noisy, mirrored, tiny and huge triangles, and collinear ones (no plane).
    from service.geometry.rigid import _kabsch_svd

    rng = np.random.default_rng(3)
    n = 600
    src = rng.normal(size=(n, 3, 3)) * rng.uniform(1e-3, 1e3, size=(n, 1, 1))
    rot = np.stack([random_rotation(rng) for _ in range(n)])
    dst = np.einsum("nij,nkj->nki", rot, src) + rng.normal(size=(n, 1, 3))
    dst += rng.normal(size=dst.shape) * rng.uniform(0, 0.3, size=(n, 1, 1)) * np.abs(src).max()
    dst[::5] = -dst[::5]  # mirror images: the best rotation is not an exact fit
    src[1::50, 2] = 3 * src[1::50, 1] - 2 * src[1::50, 0]  # collinear
    got_r, got_t = kabsch(src, dst)
    want_r, want_t = _kabsch_svd(src, dst)
    np.testing.assert_allclose(got_r, want_r, atol=1e-9)
    np.testing.assert_allclose(got_t, want_t, atol=1e-9 * np.abs(dst).max())
    np.testing.assert_allclose(np.linalg.det(got_r), 1.0, atol=1e-12)


def test_yaw_only_fit_recovers_a_rotation_about_the_given_up_axis():
    from service.geometry.rigid import (
        UP,
        kabsch_about_axis,
        rotation_about,
        rotation_between,
    )

    rng = np.random.default_rng(6)
    up = rng.normal(size=3)
    up /= np.linalg.norm(up)
    rot = rotation_about(up, 1.1) @ rotation_between(UP, up)
    src = rng.normal(size=(50, 3))
    dst = src @ rot.T + [0.2, -0.1, 0.4]
    got_r, got_t = kabsch_about_axis(src, dst, up)
    np.testing.assert_allclose(got_r, rot, atol=1e-9)
    np.testing.assert_allclose(got_t, [0.2, -0.1, 0.4], atol=1e-9)
    np.testing.assert_allclose(got_r @ UP, up, atol=1e-12)
    # Noisy points and an arbitrary rotation still give R @ UP == up exactly.
    noisy_r, _ = kabsch_about_axis(src, dst + rng.normal(0, 0.05, dst.shape), up)
    np.testing.assert_allclose(noisy_r @ UP, up, atol=1e-12)
    assert rotation_error_deg(noisy_r, rot) < 3


def test_rotation_between_opposite_vectors_is_a_half_turn():
    from service.geometry.rigid import UP, rotation_between

    rot = rotation_between(UP, -UP)
    np.testing.assert_allclose(rot @ UP, -UP, atol=1e-12)
    assert np.isclose(np.linalg.det(rot), 1.0)


def test_principal_axes_poses_are_24_distinct_rotations_one_of_them_the_truth():
    rng = np.random.default_rng(13)
    cad = rng.normal(size=(3000, 3)) * [0.5, 0.3, 0.1]  # three distinct principal variances
    rot, trans = random_rotation(rng), rng.normal(size=3)
    rots, ts = principal_axes_poses(cad @ rot.T + trans, cad)
    assert rots.shape == (24, 3, 3) and np.allclose(np.linalg.det(rots), 1.0)
    errors = [rotation_error_deg(r, rot) for r in rots]
    best = int(np.argmin(errors))
    assert errors[best] < 1e-6 and np.linalg.norm(ts[best] - trans) < 1e-9
    gaps = [rotation_error_deg(a, b) for i, a in enumerate(rots) for b in rots[i + 1 :]]
    assert min(gaps) > 89.0  # the 24 rotations of the cube's group, applied to the frames


def test_the_sweep_turns_every_pose_about_the_query_axes_through_its_centre():
    rng = np.random.default_rng(5)
    cad = rng.normal(size=(3000, 3)) * [0.5, 0.3, 0.1]
    truth = random_rotation(rng)
    query = cad @ truth.T + [0.2, -0.1, 0.4]
    frame = principal_frame(query)
    rots, ts = principal_axes_poses(query, cad, frame)
    # A 30 deg turn of the truth about the query's second axis: the 24 poses miss it by 30 deg,
    # the sweep of 3 steps (+-30, +-60 deg) holds it.
    turned = rotation_about(frame[1][:, 1], np.radians(30.0)) @ truth
    more_rot, more_t = swept_about_axes(rots, ts, *frame, steps=3)
    assert more_rot.shape == (24 * 3 * 4, 3, 3) and np.allclose(np.linalg.det(more_rot), 1.0)
    assert min(rotation_error_deg(r, turned) for r in rots) > 29.0
    # (arccos near 1 turns float rounding into ~1e-6 deg, so "holds it" is within 1e-4 deg)
    assert min(rotation_error_deg(r, turned) for r in more_rot) < 1e-4
    # Every swept pose still maps the model's centroid onto the query's.
    centroids = np.einsum("hij,j->hi", more_rot, cad.mean(0)) + more_t
    assert np.allclose(centroids, query.mean(0))
    assert swept_about_axes(rots, ts, *frame, steps=1)[0].shape == (0, 3, 3)


def test_yaw_poses_stand_the_model_upright_and_sweep_every_yaw():
    rng = np.random.default_rng(2)
    cad = rng.normal(size=(500, 3)) * [0.5, 0.3, 0.1]
    up = np.array([0.0, 0.0, 1.0])
    truth = rotation_about(up, np.radians(47.0)) @ rotation_between(UP, up)
    query = cad @ truth.T + [1.0, 2.0, 3.0]
    rots, ts = yaw_poses(query, cad, up, 36)
    assert rots.shape == (36, 3, 3) and np.allclose(rots @ UP, up)
    errors = [rotation_error_deg(r, truth) for r in rots]
    assert min(errors) < 5.0 + 1e-9  # the nearest of the 10-degree steps
    assert sorted(np.round(errors))[:2] == [3.0, 7.0]
    assert np.allclose(np.einsum("hij,j->hi", rots, cad.mean(0)) + ts, query.mean(0))
