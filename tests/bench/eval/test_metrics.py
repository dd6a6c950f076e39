import numpy as np
import pytest

from bench.eval import metrics
from service.geometry.rigid import random_rotation, rotation_about

Y, X = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])


def yaw(deg: float) -> np.ndarray:
    return rotation_about(Y, np.radians(deg))


def test_rre_of_a_known_rotation_is_its_angle():
    true = random_rotation(np.random.default_rng(0))
    assert metrics.rre(true @ rotation_about(X, np.radians(30.0)), true) == pytest.approx(30.0)
    assert metrics.rre(true, true) == pytest.approx(0.0, abs=1e-5)


def test_a_failed_pose_has_infinite_errors():
    nan_rot, nan_p = np.full((3, 3), np.nan), np.full(3, np.nan)
    assert metrics.rre(nan_rot, np.eye(3)) == np.inf
    assert metrics.rre_symmetric(nan_rot, np.eye(3), 2) == np.inf
    assert metrics.rte(nan_p, np.zeros(3)) == np.inf
    assert metrics.scd(np.zeros((4, 3)), np.zeros((4, 3)), nan_rot, nan_p) == np.inf


@pytest.mark.parametrize(
    ("order", "flip_deg", "expected"),
    [(1, 180.0, 180.0), (2, 180.0, 0.0), (2, 170.0, 10.0), (4, 90.0, 0.0), (4, 100.0, 10.0)],
)
def test_symmetric_rre_picks_the_nearest_symmetric_pose(order, flip_deg, expected):
    true = random_rotation(np.random.default_rng(1))
    estimate = true @ yaw(flip_deg)  # the CAD model turned about its own up axis
    assert metrics.rre_symmetric(estimate, true, order) == pytest.approx(expected, abs=1e-4)
    assert metrics.rre(estimate, true) == pytest.approx(flip_deg, abs=1e-4)


def test_continuous_symmetry_leaves_only_the_tilt_of_the_up_axis():
    true = random_rotation(np.random.default_rng(2))
    estimate = true @ yaw(73.0) @ rotation_about(X, np.radians(12.0))
    assert metrics.rre_symmetric(estimate, true, 0) == pytest.approx(12.0, abs=1e-4)
    brute = min(metrics.rre(estimate, true @ yaw(a)) for a in np.arange(0.0, 360.0, 0.05))
    assert metrics.rre_symmetric(estimate, true, 0) == pytest.approx(brute, abs=0.05)


def test_the_up_error_ignores_turns_about_up_and_measures_the_tilt():
    true = random_rotation(np.random.default_rng(5))
    assert metrics.up_error(true @ yaw(123.0), true) == pytest.approx(0.0, abs=1e-4)
    on_its_side = true @ rotation_about(X, np.radians(90.0)) @ yaw(40.0)
    assert metrics.up_error(on_its_side, true) == pytest.approx(90.0, abs=1e-4)
    upside_down = true @ rotation_about(X, np.radians(180.0))
    assert metrics.up_error(upside_down, true) == pytest.approx(180.0, abs=1e-4)
    assert metrics.up_error(np.full((3, 3), np.nan), true) == np.inf


def test_icp_from_a_nearly_true_pose_brings_the_scd_of_the_same_shape_near_zero():
    cad = np.random.default_rng(6).uniform(-0.5, 0.5, size=(2000, 3))
    rot, trans = random_rotation(np.random.default_rng(7)), np.array([0.2, -0.1, 0.3])
    query = cad[::2] @ rot.T + trans
    nudged = rot @ rotation_about(X, np.radians(3.0))
    before = metrics.scd(query, cad, nudged, trans + 0.01)
    after = metrics.scd_after_icp(query, cad, nudged, trans + 0.01, max_distance=0.2)
    assert after < 0.2 * before and after < 1e-3


def test_rte_and_scd_of_known_poses():
    assert metrics.rte(np.array([0.3, 0.4, 0.0]), np.zeros(3)) == pytest.approx(0.5)
    cad = np.random.default_rng(3).uniform(-0.5, 0.5, size=(200, 3))
    rot, trans = random_rotation(np.random.default_rng(4)), np.array([1.0, 2.0, 3.0])
    query = cad @ rot.T + trans
    assert metrics.scd(query, cad, rot, trans) == pytest.approx(0.0, abs=1e-9)
    two_points, origin = np.array([[0.0, 0.0, 1.0], [0.0, 2.0, 0.0]]), np.zeros((1, 3))
    assert metrics.scd(two_points, origin, np.eye(3), np.zeros(3)) == pytest.approx(1.5)


# Query 0 is nearest (by Chamfer distance) to database models 2 and 0, then 1, 3, 4, ...
CD_ROW = np.array([0.2, 0.3, 0.1, *np.arange(0.4, 2.05, 0.1)])


def test_precision_at_m_on_a_hand_made_distance_row():
    m = metrics.m_of(len(CD_ROW))  # 10% of 20 models
    assert m == 2
    assert sorted(metrics.positive_set(CD_ROW, m)) == [0, 2]
    assert metrics.precision_at_m([2, 0, 5], CD_ROW, m) == 1.0
    assert metrics.precision_at_m([0, 7], CD_ROW, m) == 0.5
    assert metrics.precision_at_m([7, 2], CD_ROW, m) == 0.5  # order within the top M is free
    assert metrics.precision_at_m([3, 4, 2], CD_ROW, m) == 0.0  # only the first M count


def test_top1_cd_is_the_distance_to_the_ground_truth_most_similar_model():
    cd_db = np.array([[0.0, 0.4, 0.2], [0.4, 0.0, 0.3], [0.2, 0.3, 0.0]])
    row = np.array([0.5, 0.6, 0.1])  # the ground-truth most similar is model 2
    assert metrics.top1_cd(2, row, cd_db) == 0.0
    assert metrics.top1_cd(0, row, cd_db) == pytest.approx(0.2)


def test_chamfer_matrix_is_zero_on_the_diagonal_and_symmetric():
    rng = np.random.default_rng(5)
    shapes = [rng.uniform(-0.5, 0.5, size=(300, 3)) * s for s in (1.0, 1.2, 0.7)]
    cd = metrics.chamfer_matrix(shapes, shapes)
    assert np.allclose(np.diag(cd), 0.0)
    assert np.allclose(cd, cd.T)
    assert cd[0, 1] > 0


def test_the_centred_chamfer_ignores_where_a_shape_file_placed_the_shape():
    rng = np.random.default_rng(6)
    shape, other = rng.uniform(-0.5, 0.5, size=(400, 3)), rng.uniform(-0.4, 0.4, size=(400, 3))
    moved = shape + np.array([0.0, -0.15, 0.05])  # the same shape, placed lower in its file
    placed = metrics.chamfer_matrix([shape], [moved, other])
    centred = metrics.chamfer_matrix([shape], [moved, other], centred=True)
    assert placed[0, 0] > 0.1  # as placed, the copy looks farther than it is
    assert centred[0, 0] == pytest.approx(0.0, abs=1e-12)
    assert centred[0, 1] > 0.02  # a different shape stays different


def test_percent_below_counts_failures_as_above_every_threshold():
    assert metrics.percent_below([1.0, 10.0, np.inf, 50.0], [5.0, 15.0, 45.0]) == [25.0, 50.0, 50.0]


def _box(rng, lo, hi, n):
    return rng.uniform(lo, hi, size=(n, 3))


@pytest.mark.parametrize(
    ("name", "expected"),
    [("square slab", 4), ("long slab", 2), ("L", 1), ("cylinder", 0), ("offset square", 4)],
)
def test_detected_rotation_order_of_simple_solids(name, expected):
    rng = np.random.default_rng(5)
    n = 12_000
    if name in ("square slab", "offset square"):
        xyz = _box(rng, [-0.5, 0.0, -0.5], [0.5, 0.1, 0.5], n)
        if name == "offset square":  # the axis is found through the centroid, not the origin
            xyz += [0.3, 0.2, -0.1]
    elif name == "long slab":
        xyz = _box(rng, [-0.5, 0.0, -0.2], [0.5, 0.1, 0.2], n)
    elif name == "L":
        xyz = np.concatenate(
            [_box(rng, [-0.5, 0, -0.5], [0.5, 0.1, 0.0], n // 2),
             _box(rng, [-0.5, 0, 0.0], [0.0, 0.1, 0.5], n // 2)]
        )  # fmt: skip
    else:
        angle, radius = rng.uniform(0, 2 * np.pi, n), 0.5 * np.sqrt(rng.uniform(0, 1, n))
        xyz = np.stack([radius * np.cos(angle), rng.uniform(0, 0.1, n), radius * np.sin(angle)], 1)
    assert metrics.detect_rotation_order(xyz) == expected


def test_detected_rotation_order_matches_the_generators_exact_symmetry():
    """The procedural shapes know their symmetry; detection from their points must agree."""
    from model.shapes import generate

    seen = set()
    for category, seeds in (("chair", range(3)), ("table", range(12))):
        for i in seeds:
            shape = generate(category, i)
            exact = shape.symmetry.rotation_order
            assert metrics.detect_rotation_order(shape.sample(15_000, seed=i)) == exact, (
                category, i, shape.style,
            )  # fmt: skip
            seen.add(exact)
    assert {1, 2, 4} <= seen  # the seeds cover the orders


def test_symmetry_detection_needs_enough_points():
    with pytest.raises(ValueError, match="at least 2000 points; got 1999"):
        metrics.detect_rotation_order(np.zeros((1999, 3)))


@pytest.mark.parametrize("order", [2, 4, 0])
def test_a_symmetric_flip_about_an_off_centre_axis_is_no_error(order):
    """A model symmetric about a vertical axis through c, not through the origin: posing it
    turned about that axis moves the translation too, and that pose is exactly right."""
    from bench.eval.tables import score

    rng = np.random.default_rng(4)
    true_rot, true_p = random_rotation(rng), rng.uniform(-0.5, 0.5, 3)
    centre = np.array([0.3, 0.0, -0.2])
    turn = yaw({2: 180.0, 4: 90.0, 0: 37.0}[order])
    est_rot, est_p = true_rot @ turn, true_p + true_rot @ (centre - turn @ centre)
    rot, p = metrics.nearest_symmetric_pose(est_rot, true_rot, true_p, order, centre)
    assert metrics.rre(est_rot, rot) == pytest.approx(0.0, abs=1e-4)
    assert metrics.rte(est_p, p) == pytest.approx(0.0, abs=1e-9)

    class Pose:
        rotation, translation, cad_id, found, ms, others = est_rot, est_p, "m", True, 1.0, ()

    class Case:
        table, category, query_id, draw, cad_role = "I", "table", "q", 0, "r"
        rotation, translation, points = true_rot, true_p, np.zeros((4, 3))

    record = score(Case, Pose, np.ones((4, 3)), order, centre)
    assert record["rre_deg"] == pytest.approx(0.0, abs=1e-4)
    assert record["rte"] == pytest.approx(0.0, abs=1e-6)
    assert record["rte_plain"] == pytest.approx(np.linalg.norm(est_p - true_p), abs=1e-6)
    # Without the symmetry the same pose is a turn away, in rotation and in translation.
    asymmetric = score(Case, Pose, np.ones((4, 3)), 1, centre)
    assert asymmetric["rre_deg"] > 30 and asymmetric["rte"] == record["rte_plain"]


def test_the_larger_of_the_two_symmetries_leaves_a_registration_undecided():
    c_model, c_query = np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.0, 0.2])
    assert metrics.either_symmetry((1, c_model), (2, c_query))[0] == 2
    assert metrics.either_symmetry((1, c_model), (2, c_query))[1] is c_query
    assert metrics.either_symmetry((4, c_model), (2, c_query))[1] is c_model
    assert metrics.either_symmetry((2, c_model), (2, c_query))[1] is c_model
    assert metrics.either_symmetry((4, c_model), (0, c_query))[0] == 0
    assert metrics.either_symmetry((0, c_model), (4, c_query))[0] == 0
