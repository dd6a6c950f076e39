"""The compiled RANSAC kernels against their definitions, written out in plain numpy here."""

import numpy as np
import pytest

from service.geometry.kernels import kabsch_from_moments, pair_moments
from service.geometry.rigid import random_rotation
from service.registration.kernels import ransac as kernels
from service.registration.ransac import RansacParams, _guided_numbers

THR_SQ = 0.045**2


def _correspondences(rng, m=400, inlier_fraction=0.5):
    src = rng.uniform(-1, 1, size=(m, 3))
    rot, trans = random_rotation(rng), rng.uniform(-1, 1, size=3)
    dst = src @ rot.T + trans + rng.normal(0, 0.01, size=src.shape)
    wrong = rng.random(m) > inlier_fraction
    dst[wrong] = rng.uniform(-1, 1, size=(wrong.sum(), 3)) + trans
    return src, dst


def _compatible(both, a, b, p: RansacParams) -> bool:
    gap = (both[a] - both[b]).astype(np.float32)
    src_sq, dst_sq = float((gap[:3] ** 2).sum()), float((gap[3:] ** 2).sum())
    similar = min(src_sq, dst_sq) >= p.edge_similarity**2 * max(src_sq, dst_sq)
    return similar and dst_sq >= (p.min_edge * p.distance) ** 2


def test_guided_triples_take_the_first_compatible_tries():
    rng = np.random.default_rng(0)
    src, dst = _correspondences(rng)
    p = RansacParams(distance=0.045)
    both = np.concatenate([src, dst], axis=1).astype(np.float32)
    first, second, third = _guided_numbers(rng, 300, len(src), p)
    idx = kernels.guided_triples(
        both, first, second, third,
        np.float32(p.edge_similarity**2), np.float32((p.min_edge * p.distance) ** 2),
    )  # fmt: skip
    for r in range(len(idx)):
        a = first[r, 0]
        b = next((t for t in second[r] if _compatible(both, a, t, p)), None)
        c = None
        if b is not None:
            ok = [t for t in third[r] if _compatible(both, a, t, p) and _compatible(both, b, t, p)]
            c = ok[0] if ok else None
        expected = [a, a, a] if c is None else [a, b, c]
        assert idx[r].tolist() == expected, r
    guided = idx[:, 0] != idx[:, 1]
    assert 0.2 < guided.mean() < 1.0  # both outcomes are exercised


def test_valid_samples_check_indices_edges_and_area():
    rng = np.random.default_rng(1)
    src, dst = _correspondences(rng, m=60, inlier_fraction=0.8)
    idx = rng.integers(0, 60, size=(2000, 3))
    idx[:50, 1] = idx[:50, 0]  # repeated indices
    src_tri, dst_tri = np.take(src, idx, axis=0), np.take(dst, idx, axis=0)
    src_tri[50:60, 2] = (src_tri[50:60, 0] + src_tri[50:60, 1]) / 2  # collinear sources
    ok = kernels.valid_samples(src_tri, dst_tri, idx, 0.9, 0.01 * 0.045**2)
    for r in range(len(idx)):
        distinct = len(set(idx[r].tolist())) == 3
        edges = [
            [np.linalg.norm(t[r, i] - t[r, j]) for t in (src_tri, dst_tri)]
            for i, j in ((0, 1), (0, 2), (1, 2))
        ]
        similar = all(min(s, d) >= 0.9 * max(s, d) for s, d in edges)
        normal = np.cross(src_tri[r, 1] - src_tri[r, 0], src_tri[r, 2] - src_tri[r, 0])
        assert ok[r] == (distinct and similar and np.linalg.norm(normal) > 0.01 * 0.045**2), r
    assert not ok[:60].any() and 0 < ok.sum() < len(ok)


def test_inlier_counts_are_those_of_applying_the_poses():
    """Also for pairs near the threshold: many residuals are within noise of 0.045."""
    rng = np.random.default_rng(3)
    src = rng.uniform(-1, 1, size=(500, 3)) * 3
    rot = np.stack([random_rotation(rng) for _ in range(40)])
    trans = rng.uniform(-2, 2, size=(40, 3))
    dst = src @ rot[0].T + trans[0] + rng.normal(0, 0.03, size=src.shape)
    residual = np.einsum("hij,sj->hsi", rot, src) + trans[:, None] - dst[None]
    inside = (residual**2).sum(axis=-1) < THR_SQ
    src_rows, dst_rows = np.ascontiguousarray(src.T), np.ascontiguousarray(dst.T)
    counted = kernels.count_inliers(src_rows, dst_rows, rot, trans, THR_SQ)
    assert inside[0].sum() > 100
    np.testing.assert_array_equal(counted, inside.sum(axis=1))
    for h in (0, 1):
        mask = kernels.inlier_mask(src_rows, dst_rows, rot[h], trans[h], THR_SQ)
        np.testing.assert_array_equal(mask, inside[h])


def test_distinct_top_is_the_greedy_pick_in_score_order():
    rng = np.random.default_rng(4)
    rot = np.stack([random_rotation(rng) for _ in range(60)])
    rot[1::4] = rot[0]  # copies of one pose
    rot[2::4] = rot[3]
    score = rng.integers(0, 20, size=60)
    cos_min = np.cos(np.radians(10.0))
    for k, look in ((8, 60), (8, 20), (100, 60)):
        kept: list[int] = []
        for c in np.argsort(-score, kind="stable")[:look]:
            if len(kept) < k and all(
                (np.trace(rot[c].T @ rot[o]) - 1) / 2 <= cos_min for o in kept
            ):
                kept.append(int(c))
        assert kernels.distinct_top(rot, score, k, cos_min, look).tolist() == kept


def test_kernels_refuse_arrays_of_another_type_or_layout():
    """Explicit signatures: a wrong array is an error, never a second compilation mid-request."""
    rot, trans = np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 3))
    rows = np.zeros((3, 10))
    with pytest.raises(TypeError):
        kernels.count_inliers(rows.astype(np.float32), rows, rot, trans, THR_SQ)
    with pytest.raises(TypeError):
        kernels.count_inliers(np.zeros((10, 3)).T, rows, rot, trans, THR_SQ)  # not C-ordered


def _kabsch_from_moments_numpy(src_mean, dst_mean, cov):
    """The numpy code kernels.kabsch_from_moments replaced (a copy of
    tests/service/geometry/test_kernels.py)."""
    u, _, vt = np.linalg.svd(cov)
    rot = vt.T @ u.T
    if np.linalg.det(rot) < 0:
        vt[2] = -vt[2]
        rot = vt.T @ u.T
    return rot, dst_mean - rot @ src_mean


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_gather_pairs_gives_every_form_of_the_same_correspondences(dtype):
    rng = np.random.default_rng(9)
    src_points = rng.normal(size=(50, 3)).astype(dtype)
    dst_points = rng.normal(size=(70, 3)).astype(dtype)
    src_index, dst_index = rng.integers(0, 50, size=200), rng.integers(0, 70, size=200)
    both, src, dst, src_rows, dst_rows = kernels.gather_pairs(
        src_points, dst_points, src_index, dst_index
    )
    want_src, want_dst = src_points[src_index].astype(np.float64), dst_points[dst_index]
    assert np.array_equal(src, want_src) and np.array_equal(dst, want_dst)
    assert np.array_equal(src_rows, want_src.T) and np.array_equal(dst_rows, want_dst.T)
    assert both.dtype == np.float32
    assert np.array_equal(both, np.concatenate([want_src, want_dst], axis=1).astype(np.float32))
    assert src_rows.flags.c_contiguous and both.flags.c_contiguous


def _refine_reference(src, dst, rot, trans, thr_sq, rounds):
    """The Python loop kernels.refine_pose replaced (ransac._refine with kabsch)."""
    rows = (np.ascontiguousarray(src.T), np.ascontiguousarray(dst.T))
    inliers = kernels.inlier_mask(*rows, rot, trans, thr_sq)
    for _ in range(rounds):
        _, sm, dm, cov = pair_moments(src, dst, np.arange(len(src)), inliers)
        new_rot, new_trans = _kabsch_from_moments_numpy(sm, dm, cov)
        new_inliers = kernels.inlier_mask(*rows, new_rot, new_trans, thr_sq)
        if new_inliers.sum() < inliers.sum():
            break
        same = np.array_equal(new_inliers, inliers)
        rot, trans, inliers = new_rot, new_trans, new_inliers
        if same:
            break
    return rot, trans, inliers


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_compiled_polish_is_the_python_loop_to_the_bit(seed):
    rng = np.random.default_rng(seed)
    src, dst = _correspondences(rng, m=800, inlier_fraction=0.4)
    # A rough start: the true pose, turned a little.
    true_rot, true_trans = kabsch_from_moments(
        *pair_moments(src, dst, np.arange(800), np.ones(800, bool))[1:]
    )
    start = random_rotation(rng) if seed == 2 else true_rot  # seed 2: a bad start
    for rounds in (0, 1, 3):
        got = kernels.refine_pose(
            src, dst, np.ascontiguousarray(src.T), np.ascontiguousarray(dst.T),
            np.ascontiguousarray(start), true_trans, THR_SQ * 4, rounds, np.zeros((0, 3)),
        )  # fmt: skip
        want = _refine_reference(src, dst, start, true_trans, THR_SQ * 4, rounds)
        for g, w in zip(got, want, strict=True):
            assert np.array_equal(g, w)
