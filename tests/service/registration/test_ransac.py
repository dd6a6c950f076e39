import numpy as np
import pytest

from service.geometry.rigid import kabsch, random_rotation, rotation_error_deg
from service.registration.ransac import RansacParams, RansacSearch, ransac, run_together


def _pairs(rng, n, outlier_fraction, noise=0.002):
    src = rng.uniform(-0.5, 0.5, size=(n, 3))
    rot, trans = random_rotation(rng), rng.uniform(-1, 1, size=3)
    dst = src @ rot.T + trans + rng.normal(0, noise, size=src.shape)
    outliers = rng.random(n) < outlier_fraction
    dst[outliers] = rng.uniform(-1.5, 1.5, size=(outliers.sum(), 3)) + trans
    return src, dst, rot, trans, outliers


def test_a_continued_search_counts_its_first_samples_and_can_only_gain_inliers():
    rng = np.random.default_rng(5)
    src, dst, rot, _, _ = _pairs(rng, 1500, 0.97)
    params = RansacParams(distance=0.01, max_iterations=2000, confidence=0.999999)
    search = RansacSearch(src, dst, params, np.random.default_rng(1), kabsch)
    search.run(250)
    short = search.result()
    assert short.iterations == 250
    search.run(2000)
    full = search.result()
    assert full.iterations == 2000  # 250 + 1750: the screening samples are not drawn again
    assert full.n_inliers >= short.n_inliers
    assert rotation_error_deg(full.rotation, rot) < 1.0
    # One run with the whole budget is the plain function, sample for sample.
    again = RansacSearch(src, dst, params, np.random.default_rng(1), kabsch)
    again.run(2000)
    plain = ransac(src, dst, params, np.random.default_rng(1))
    assert np.array_equal(again.result().rotation, plain.rotation)
    assert np.array_equal(again.result().inliers, plain.inliers)


def _searches(seed: int):
    """Searches over sets of different sizes and outlier rates; one (all on a line) gives no
    valid sample at all."""
    rng = np.random.default_rng(seed)
    sets = [_pairs(rng, n, f)[:2] for n, f in ((900, 0.9), (40, 0.5), (2500, 0.97), (300, 0.0))]
    line = np.linspace(0, 1, 50)[:, None] * np.ones(3)
    sets.append((line, line + 0.1))
    params = RansacParams(distance=0.01)
    return [
        RansacSearch(src, dst, params, np.random.default_rng([seed, i]), kabsch)
        for i, (src, dst) in enumerate(sets)
    ]


@pytest.mark.parametrize("n", [250, 1000])
def test_searches_run_together_draw_and_find_what_they_find_one_by_one(n):
    # The engine's screening runs every set's first batch in one vectorised pass; each set must
    # end with the samples, hypotheses and pose of its own run, bit for bit.
    alone, together = _searches(3), _searches(3)
    for search in alone:
        search.run(n)
    run_together(together, n)
    for a, b in zip(alone, together, strict=True):
        assert a.done == b.done == n and a.best[0] == b.best[0]
        for x, y in zip(a.hypotheses(), b.hypotheses(), strict=True):
            np.testing.assert_array_equal(x, y)
        ra, rb = a.result(), b.result()
        assert ra.found == rb.found
        np.testing.assert_array_equal(ra.rotation, rb.rotation)
        np.testing.assert_array_equal(ra.inliers, rb.inliers)
    assert not together[-1].found  # the collinear set: no valid sample
    # Continued afterwards (the finalists), they stay equal too.
    alone[2].run(2000)
    together[2].run(2000)
    np.testing.assert_array_equal(alone[2].result().rotation, together[2].result().rotation)


def test_searches_continued_together_find_what_they_find_one_by_one():
    # The finalists go on from their screening together: one batch each, from where each is.
    alone, together = _searches(5), _searches(5)
    for search in alone:
        search.run(250)
    run_together(together, 250)
    picked = [0, 2, 3]
    for i in picked:
        alone[i].run(1000)
    run_together([together[i] for i in picked], 1000)
    for i in picked:
        a, b = alone[i], together[i]
        assert a.done == b.done and a.best[0] == b.best[0]
        np.testing.assert_array_equal(a.result().rotation, b.result().rotation)
        np.testing.assert_array_equal(a.hypotheses()[0], b.hypotheses()[0])
    # The outlier-free set was confident after its screening: neither way draws again.
    assert alone[3].done == together[3].done == 250


def test_searches_with_more_than_a_batch_left_run_one_by_one():
    alone, together = _searches(4), _searches(4)
    for searches in (alone, together):
        searches[0].run(100)
    for search in alone:
        search.run(1500)  # more than a batch: no vectorised pass
    run_together(together, 1500)
    for a, b in zip(alone, together, strict=True):
        assert a.done == b.done
        np.testing.assert_array_equal(a.result().rotation, b.result().rotation)


@pytest.mark.parametrize("outlier_fraction", [0.0, 0.5, 0.8])
def test_pose_recovered_despite_outlier_correspondences(outlier_fraction):
    rng = np.random.default_rng(1)
    src, dst, rot, trans, outliers = _pairs(rng, 2000, outlier_fraction)
    fit = ransac(src, dst, RansacParams(distance=0.01), np.random.default_rng(7))
    assert fit.found
    assert rotation_error_deg(fit.rotation, rot) < 0.5
    assert np.linalg.norm(fit.translation - trans) < 0.005
    # The inlier set is the true one, up to outliers that land near their true spot by chance.
    assert (fit.inliers & outliers).sum() <= 0.01 * len(src)
    assert fit.inliers[~outliers].mean() > 0.95


def test_same_seed_gives_bit_identical_pose():
    rng = np.random.default_rng(2)
    src, dst, *_ = _pairs(rng, 1500, 0.7)
    params = RansacParams(distance=0.01)
    a = ransac(src, dst, params, np.random.default_rng(3))
    b = ransac(src, dst, params, np.random.default_rng(3))
    assert np.array_equal(a.rotation, b.rotation) and np.array_equal(a.translation, b.translation)
    assert np.array_equal(a.inliers, b.inliers)


def test_pure_noise_finds_no_consistent_pose():
    rng = np.random.default_rng(4)
    src, dst = rng.uniform(-1, 1, (500, 3)), rng.uniform(-1, 1, (500, 3))
    fit = ransac(src, dst, RansacParams(distance=0.001, max_iterations=3000), rng)
    assert fit.n_inliers < 10


def test_early_stop_with_clean_correspondences():
    rng = np.random.default_rng(5)
    src, dst, *_ = _pairs(rng, 500, 0.0)
    fit = ransac(src, dst, RansacParams(distance=0.01, max_iterations=100_000), rng)
    assert fit.iterations <= 1_000  # one batch: an all-inlier sample is certain at once


def test_guided_sampling_finds_a_pose_that_uniform_sampling_misses_at_the_same_budget():
    # 3% right matches, as between different instances of a category: a uniform triple is all
    # right with probability 3e-5, so 2,000 draws rarely hold one; guided draws do.
    rng = np.random.default_rng(11)
    src, dst, rot, trans, _ = _pairs(rng, 3000, 0.97)
    guided = RansacParams(distance=0.01, max_iterations=2000)
    uniform = RansacParams(distance=0.01, max_iterations=2000, guided_tries=0)
    hits = {
        name: [
            rotation_error_deg(ransac(src, dst, p, np.random.default_rng(s)).rotation, rot) < 1.0
            for s in range(5)
        ]
        for name, p in (("guided", guided), ("uniform", uniform))
    }
    assert all(hits["guided"]) and not any(hits["uniform"])


def test_the_most_inlier_distinct_hypotheses_are_kept_best_first():
    rng = np.random.default_rng(12)
    src, dst, rot, *_ = _pairs(rng, 1000, 0.9)
    params = RansacParams(distance=0.01, keep=5, max_iterations=3000)
    fit = ransac(src, dst, params, np.random.default_rng(1))
    rots, trans, counts = fit.hypotheses
    assert rots.shape == (5, 3, 3) and trans.shape == (5, 3) and counts.shape == (5,)
    assert (np.diff(counts) <= 0).all()
    assert rotation_error_deg(rots[0], rot) < 2.0  # the true pose first, then wrong ones
    # One per pose: no two kept rotations are within distinct_deg of each other.
    gaps = [rotation_error_deg(a, b) for i, a in enumerate(rots) for b in rots[i + 1 :]]
    assert min(gaps) >= params.distinct_deg


def test_too_few_correspondences_is_an_error():
    with pytest.raises(ValueError, match=">= 3 paired points"):
        ransac(
            np.zeros((2, 3)), np.zeros((2, 3)), RansacParams(distance=0.1), np.random.default_rng()
        )


def test_a_search_of_indexed_pairs_is_the_search_of_the_gathered_ones():
    """of_pairs gathers (query index, CAD index) rows itself; the same samples and answer as a
    search over the gathered points, in float32 as the engine's points are."""
    rng = np.random.default_rng(6)
    src, dst, rot, _, _ = _pairs(rng, 600, 0.8)
    src, dst = src.astype(np.float32), dst.astype(np.float32)
    order = rng.permutation(600)  # the true correspondences, shuffled
    pairs = np.stack([order, order], axis=1)
    params = RansacParams(distance=0.01)
    indexed = RansacSearch.of_pairs(src, dst, pairs, params, np.random.default_rng(2), kabsch)
    gathered = RansacSearch(
        src[pairs[:, 1]], dst[pairs[:, 0]], params, np.random.default_rng(2), kabsch
    )
    for search in (indexed, gathered):
        search.run(1000)
    a, b = indexed.result(), gathered.result()
    assert np.array_equal(a.rotation, b.rotation) and np.array_equal(a.inliers, b.inliers)
    assert rotation_error_deg(a.rotation, rot) < 1.0
    with pytest.raises(ValueError, match="needs >= 3 pairs"):
        RansacSearch.of_pairs(src, dst, pairs[:2], params, np.random.default_rng(2), kabsch)
    with pytest.raises(ValueError, match="indices out of range"):
        RansacSearch.of_pairs(src[:100], dst, pairs, params, np.random.default_rng(2), kabsch)


def test_a_yaw_only_search_refines_compiled_as_the_python_loop_and_stays_upright():
    """With YawFit the refinement runs from the inliers' moments (compiled); with
    kabsch_about_axis itself, the same fit, the Python loop: the same pose to rounding, the
    same inliers, and the model's up exactly on `up`."""
    from functools import partial

    from service.geometry.rigid import (
        UP,
        YawFit,
        kabsch_about_axis,
        rotation_about,
        rotation_between,
    )

    rng = np.random.default_rng(11)
    up = rng.normal(size=3)
    up /= np.linalg.norm(up)
    src, dst, _, trans, outliers = _pairs(rng, 1500, 0.6)
    rot = rotation_about(up, 2.0) @ rotation_between(UP, up)
    dst[~outliers] = (
        src[~outliers] @ rot.T + trans + rng.normal(0, 0.002, (int((~outliers).sum()), 3))
    )
    params = RansacParams(distance=0.01)
    compiled = ransac(src, dst, params, np.random.default_rng(3), fit=YawFit(up))
    loop = ransac(src, dst, params, np.random.default_rng(3), fit=partial(kabsch_about_axis, up=up))
    assert compiled.found and np.array_equal(compiled.inliers, loop.inliers)
    np.testing.assert_allclose(compiled.rotation, loop.rotation, rtol=0, atol=1e-12)
    np.testing.assert_allclose(compiled.translation, loop.translation, rtol=0, atol=1e-12)
    np.testing.assert_allclose(compiled.rotation @ UP, up, rtol=0, atol=1e-12)
    assert rotation_error_deg(compiled.rotation, rot) < 0.5
    again = ransac(src, dst, params, np.random.default_rng(3), fit=YawFit(up))
    assert np.array_equal(again.rotation, compiled.rotation)
    assert np.array_equal(again.translation, compiled.translation)
