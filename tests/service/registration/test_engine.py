import gc
import time
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from model.shapes import generate
from service.features.base import Features
from service.features.classical import ClassicalExtractor
from service.geometry.rigid import (
    UP,
    random_rotation,
    rotation_about,
    rotation_between,
    rotation_error_up_to_symmetry,
)
from service.registration.engine import RegistrationEngine
from service.registration.matching import nn_k_pairs
from service.registration.params import EngineParams, RegisterOptions
from service.registration.ransac import RansacParams

ENGINE = RegistrationEngine(EngineParams(ransac=RansacParams(distance=0.045)))


def _pose(seed):
    rng = np.random.default_rng(100 + seed)
    return random_rotation(rng), rng.uniform(-0.5, 0.5, size=3)


def test_exact_features_recover_a_random_pose_through_the_mirror_ambiguity():
    cad_xyz = generate("chair", 0).sample(3000, seed=0)
    # Exact up to the mirror: a point and its mirror image about x = 0 share one feature.
    feats = np.c_[np.abs(cad_xyz[:, 0]), cad_xyz[:, 1:]].astype(np.float32)
    keep = np.random.default_rng(1).choice(len(cad_xyz), 1500, replace=False)
    rot, trans = _pose(0)
    query = Features((cad_xyz[keep] @ rot.T + trans).astype(np.float32), feats[keep], feats[0])
    cad = Features(cad_xyz, feats, feats[0])
    result = ENGINE.register(query, cad, g=2, options=RegisterOptions(seed=0))
    assert result.found and result.reason == ""
    assert rotation_error_up_to_symmetry(result.rotation, rot, [np.eye(3)]) < 0.5
    assert np.linalg.norm(result.translation - trans) < 0.005
    assert result.scd < 1e-3


@pytest.mark.parametrize("category,g,seed", [("chair", 2, 1), ("chair", 2, 2), ("table", 4, 3)])
def test_fpfh_recovers_a_random_pose_of_a_resampled_shape(category, g, seed):
    shape = generate(category, seed)
    extractor = ClassicalExtractor()
    cad = extractor.extract(shape.sample(5000, seed=seed))
    rot, trans = _pose(seed)
    # Another sampling of the surface: no query point coincides with a CAD point.
    query = extractor.extract(shape.sample(5000, seed=seed + 1000) @ rot.T + trans)
    result = ENGINE.register(query, cad, g=g, options=RegisterOptions(seed=0))
    assert result.found
    err = rotation_error_up_to_symmetry(result.rotation, rot, shape.rotations_about_up())
    assert err < 3.0
    # The symmetry group is about the origin, so the translation is unambiguous.
    assert np.linalg.norm(result.translation - trans) < 0.02
    assert result.scd < 0.015  # about half a voxel: the surfaces coincide
    assert result.scd <= result.scd_before_refine  # ICP is kept only when it helps


def _resampled_table():
    """FPFH of a generated table (G = 4: 9 correspondence sets) and of a posed resampling."""
    shape = generate("table", 5)
    extractor = ClassicalExtractor()
    cad = extractor.extract(shape.sample(4000, seed=0))
    rot, trans = _pose(5)
    query = extractor.extract(shape.sample(4000, seed=1) @ rot.T + trans)
    return query, cad


def test_same_seed_same_pose_and_every_candidate_is_reported():
    query, cad = _resampled_table()
    a, b = (ENGINE.register(query, cad, g=4, options=RegisterOptions(seed=9)) for _ in range(2))
    assert np.array_equal(a.rotation, b.rotation) and np.array_equal(a.translation, b.translation)
    # One unconstrained set plus the 8 cyclic part mappings of G = 4.
    assert len(a.candidates) == 9 and a.candidates[0].mapping is None
    # The 3 finalists of the screening get a refined pose and an exact SCD; the other 6 sets
    # are reported as screened out, with their feature inliers and no pose.
    finalists = [c for c in a.candidates if not c.screened_out]
    assert len(finalists) == ENGINE.params.finalists
    assert all(c.found and np.isfinite(c.scd) for c in finalists)
    out = [c for c in a.candidates if c.screened_out]
    assert all(not c.found and c.scd == np.inf and c.n_inliers > 0 for c in out)
    # The verified runners-up compete with the sets' own poses: never worse than the best set.
    assert a.scd_before_refine <= min(c.scd for c in a.candidates if c.found)


def test_each_constrained_set_is_nn_k_within_its_part_pairs():
    # The symmetry-aided matching searches each CAD part once for every query point; a set
    # must still be exactly nn_K of each query part within the CAD part it is mapped to.
    query, cad = _resampled_table()
    seg_q = ENGINE._segment(query, 4, np.random.default_rng(0))
    sets = ENGINE.correspondence_sets(query, cad, 4, None, seg_q)
    seg_c = ENGINE._cad_segment(cad, 4)
    k = ENGINE.params.k
    np.testing.assert_array_equal(sets[0][1], nn_k_pairs(query.local, cad.local, k))
    for mapping, pairs in sets[1:]:
        expected = [
            nn_k_pairs(
                query.local, cad.local, k,
                np.flatnonzero(seg_q.labels == i), np.flatnonzero(seg_c.labels == j),
            )
            for i, j in enumerate(mapping)
        ]  # fmt: skip
        np.testing.assert_array_equal(pairs, np.concatenate(expected))


def test_a_model_without_a_finalist_set_still_gets_its_best_screened_pose():
    # With one finalist over two models, the screening leaves one model none: its best
    # screened set is refined and scored all the same, so every model has a pose to compare.
    extractor = ClassicalExtractor()
    rot, trans = _pose(6)
    query = extractor.extract(generate("table", 6).sample(4000, seed=1) @ rot.T + trans)
    cads = [(extractor.extract(generate("table", i).sample(4000, seed=0)), 4) for i in (6, 7)]
    engine = RegistrationEngine(replace(ENGINE.params, finalists=1))
    results, _ = engine.register_many(query, cads, RegisterOptions(seed=0))
    assert all(r.found and np.isfinite(r.scd) for r in results)
    scored = [[c for c in r.candidates if not c.screened_out] for r in results]
    assert sorted(len(s) for s in scored) == [1, 1]  # the finalist, and the other's best
    # The model the query was sampled from fits it better (the pose is another test's job: one
    # finalist is a small budget).
    assert results[0].scd < results[1].scd


@pytest.mark.parametrize("options", [{}, {"up": UP}], ids=["6-dof", "up"])
def test_the_answers_are_the_same_on_any_number_of_threads(options):
    # The pieces a request runs at once (workers.py) carry their own generators: a table
    # against two models, one of them a chair (G = 2), on 1 and 3 threads; with `up` the
    # fits are the Python yaw-only ones.
    extractor = ClassicalExtractor()
    rot, trans = _pose(8)
    query = extractor.extract(generate("table", 8).sample(4000, seed=1) @ rot.T + trans)
    cads = [
        (extractor.extract(generate("table", 8).sample(4000, seed=0)), 4),
        (extractor.extract(generate("chair", 2).sample(4000, seed=0)), 2),
    ]
    answers = [
        RegistrationEngine(ENGINE.params, threads=n).register_many(
            query, cads, RegisterOptions(seed=3, **options)
        )[0]
        for n in (1, 3)
    ]
    for one, three in zip(*answers, strict=True):
        np.testing.assert_array_equal(one.rotation, three.rotation)
        np.testing.assert_array_equal(one.translation, three.translation)
        assert (one.scd, one.n_inliers, one.refined) == (three.scd, three.n_inliers, three.refined)
        assert [(c.mapping, c.scd, c.n_inliers) for c in one.candidates] == [
            (c.mapping, c.scd, c.n_inliers) for c in three.candidates
        ]
        assert [h.scd for h in one.other_poses] == [h.scd for h in three.other_poses]


def _half_turn_ambiguous_chair():
    """A posed chair whose feature matches favour the wrong pose: the chair half-turned about
    its up axis, back in front.

    Features are random codes. The query points whose half-turned image lies on the chair too
    (the seat, the legs) carry the code of that image: the wrong pose's inliers. Of the rest, a
    quarter carry their own code (the right pose's inliers, fewer) and the others a random one.
    """
    rng = np.random.default_rng(3)
    cad_xyz = generate("chair", 4).sample(2500, seed=0)
    codes = rng.normal(size=(len(cad_xyz), 8)).astype(np.float32)
    keep = rng.choice(len(cad_xyz), 1500, replace=False)
    half_turn = np.diag([-1.0, 1.0, -1.0])
    dist, image = cKDTree(cad_xyz).query(cad_xyz[keep] @ half_turn.T)
    on_chair = dist < 0.01
    own = ~on_chair & (rng.random(len(keep)) < 0.25)
    feats = rng.normal(size=(len(keep), 8)).astype(np.float32)
    feats[on_chair], feats[own] = codes[image[on_chair]], codes[keep[own]]
    assert on_chair.sum() > own.sum() > 100
    rot, trans = _pose(7)
    query = Features((cad_xyz[keep] @ rot.T + trans).astype(np.float32), feats, feats[0])
    return query, Features(cad_xyz, codes, codes[0]), rot


def test_geometric_verification_picks_the_pose_that_fits_the_shape():
    query, cad, rot = _half_turn_ambiguous_chair()
    params = EngineParams(ransac=RansacParams(distance=0.045), use_symmetry=False)
    errors = {}
    for verify in (8, 0):
        engine = RegistrationEngine(replace(params, verify_poses=verify))
        errors[verify] = [
            rotation_error_up_to_symmetry(
                engine.register(query, cad, g=1, options=RegisterOptions(seed=s)).rotation,
                rot,
                [np.eye(3)],
            )
            for s in range(6)
        ]
    assert max(errors[8]) < 1.0  # every seed: the half-turned chair has its back in front
    assert min(errors[0]) > 170.0  # by feature inliers alone, the half turn wins


def test_without_symmetry_only_the_unconstrained_set_is_tried():
    engine = RegistrationEngine(EngineParams(use_symmetry=False))
    shape = generate("chair", 3)
    extractor = ClassicalExtractor()
    cad = extractor.extract(shape.sample(3000, seed=0))
    query = extractor.extract(shape.sample(3000, seed=1))
    result = engine.register(query, cad, g=2, options=RegisterOptions(seed=0))
    assert len(result.candidates) == 1 and not result.used_symmetry


def test_past_the_deadline_verification_is_skipped_and_the_result_says_so():
    query, cad, _ = _half_turn_ambiguous_chair()
    engine = RegistrationEngine(
        EngineParams(ransac=RansacParams(distance=0.045), use_symmetry=False)
    )
    late = engine.register(
        query, cad, g=1, options=RegisterOptions(seed=0, deadline=time.perf_counter() - 1.0)
    )
    on_time = engine.register(query, cad, g=1, options=RegisterOptions(seed=0))
    assert late.timed_out and not on_time.timed_out
    # Without verification, the pose with the most feature inliers stands: the half turn.
    assert rotation_error_up_to_symmetry(late.rotation, _pose(7)[0], [np.eye(3)]) > 170.0


@pytest.mark.parametrize("threads", [1, 2])
def test_past_the_deadline_the_screened_sets_still_give_a_pose(threads):
    # Every set draws one batch before the deadline is checked, in the screening and again in
    # the final round, so a late request still has poses to pick from (and says it was late),
    # whichever group of sets each thread runs.
    query, cad = _resampled_table()
    engine = RegistrationEngine(ENGINE.params, threads=threads)
    late = engine.register(
        query, cad, g=4, options=RegisterOptions(seed=9, deadline=time.perf_counter() - 1.0)
    )
    assert late.found and late.timed_out and np.isfinite(late.scd)
    assert sum(not c.screened_out for c in late.candidates) == ENGINE.params.finalists


def test_principal_axes_poses_register_a_full_view_that_the_features_cannot():
    # Features that are pure noise: no correspondence is right, and RANSAC's few samples
    # (200) find no pose near the truth. No ICP (refine=False), which from a rough pose on
    # a clean full view would converge anyway.
    cad_xyz = generate("chair", 6).sample(2500, seed=0)
    rng = np.random.default_rng(4)
    rot, trans = _pose(9)
    # The same points, shuffled and posed: their principal axes are the CAD model's, exactly.
    query_xyz = (rng.permutation(cad_xyz) @ rot.T + trans).astype(np.float32)
    cad = Features(cad_xyz, rng.normal(size=(2500, 8)).astype(np.float32), np.zeros(8))
    query = Features(query_xyz, rng.normal(size=(2500, 8)).astype(np.float32), np.zeros(8))
    ransac = RansacParams(distance=0.045, max_iterations=200)
    params = EngineParams(ransac=ransac, use_symmetry=False)
    errors = {}
    for on in (True, False):
        result = RegistrationEngine(replace(params, principal_axes=on)).register(
            query, cad, g=1, options=RegisterOptions(seed=0, refine=False)
        )
        errors[on] = rotation_error_up_to_symmetry(result.rotation, rot, [np.eye(3)])
    assert errors[True] < 0.1 and errors[False] > 15.0


def test_with_up_the_yaw_poses_register_a_full_view_that_the_features_cannot():
    # As above, with gravity known: the yaws about `up` stand in for the principal axes. No ICP
    # (refine=False), which from a rough pose on a clean full view would converge anyway.
    cad_xyz = generate("chair", 6).sample(2500, seed=0)
    rng = np.random.default_rng(4)
    up = np.array([0.3, 0.2, 0.9]) / np.linalg.norm([0.3, 0.2, 0.9])
    rot = rotation_about(up, np.radians(133.0)) @ rotation_between(UP, up)
    query_xyz = (rng.permutation(cad_xyz) @ rot.T + [0.3, -0.2, 1.0]).astype(np.float32)
    cad = Features(cad_xyz, rng.normal(size=(2500, 8)).astype(np.float32), np.zeros(8))
    query = Features(query_xyz, rng.normal(size=(2500, 8)).astype(np.float32), np.zeros(8))
    params = EngineParams(
        ransac=RansacParams(distance=0.045, max_iterations=200), use_symmetry=False
    )
    errors = {}
    for yaws in (36, 0):
        result = RegistrationEngine(replace(params, up_yaws=yaws)).register(
            query, cad, g=1, options=RegisterOptions(seed=0, up=up, refine=False)
        )
        errors[yaws] = rotation_error_up_to_symmetry(result.rotation, rot, [np.eye(3)])
        assert np.allclose(result.rotation @ UP, up, atol=1e-6)  # upright either way
    assert errors[36] <= 5.0 and errors[0] > 15.0  # within half a 10-degree step, unrefined


def test_a_dropped_model_leaves_the_engine_caches():
    engine = RegistrationEngine(EngineParams(ransac=RansacParams(distance=0.045)))
    xyz = generate("chair", 7).sample(1500, seed=0)
    feats = ClassicalExtractor().extract(xyz)
    cad = Features(feats.xyz.copy(), feats.local.copy(), feats.global_.copy())
    engine.prepare(cad, g=2)
    assert len(engine._cad_segments._entries) == 1 and len(engine.geometry) == 1
    del cad, feats  # an index swap drops the model's arrays
    gc.collect()
    assert not engine._cad_segments._entries and not len(engine.geometry)
