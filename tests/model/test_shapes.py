"""Procedural chairs and tables: determinism, canonical pose, real symmetries, sampling, OBJ."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest
from scipy.spatial import cKDTree

from model.shapes import (
    CATEGORIES,
    STYLES,
    Shape,
    generate,
    generate_chair,
    generate_table,
    sample_surface,
    write_obj,
)
from model.shapes.chair_legs import BASES as CHAIR_BASES
from model.shapes.chair_parts import sample_seat
from model.shapes.mesh import merge
from model.shapes.primitives import box, cylinder, rot_y
from model.shapes.table_bases import BASES as TABLE_BASES
from model.shapes.tables import sample_top

SEEDS = range(40)
N_SYM = 20_000


@functools.cache
def _first_seed_of_each_style(category: str) -> list[int]:
    found: dict[str, int] = {}
    for seed in SEEDS:
        found.setdefault(generate(category, seed).style, seed)
    return sorted(found.values())


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """One-sided Chamfer: mean distance from each point of ``a (N, 3)`` to its nearest in ``b``."""
    return float(cKDTree(b).query(a)[0].mean())


def _reflect(xyz: np.ndarray, normal) -> np.ndarray:
    n = np.asarray(normal, dtype=np.float64)
    return xyz - 2.0 * (xyz @ n)[:, None] * n


def test_same_seed_same_shape_and_samples():
    for category in CATEGORIES:
        a, b = generate(category, 7), generate(category, 7)
        assert a.style == b.style and a.symmetry == b.symmetry
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)
        np.testing.assert_array_equal(a.sample(500, seed=3), b.sample(500, seed=3))
        assert not np.array_equal(a.sample(500, seed=3), a.sample(500, seed=4))


def test_different_seeds_differ():
    for category in CATEGORIES:
        shapes = [generate(category, s) for s in range(10)]
        for a, b in itertools.pairwise(shapes):
            assert a.vertices.shape != b.vertices.shape or not np.allclose(a.vertices, b.vertices)


def test_generate_dispatches_and_styles_vary():
    assert generate("chair", 3).vertices.tobytes() == generate_chair(3).vertices.tobytes()
    assert generate("table", 3).vertices.tobytes() == generate_table(3).vertices.tobytes()
    for category in CATEGORIES:
        styles = {generate(category, s).style for s in SEEDS}
        assert styles <= set(STYLES[category])
        assert len(styles) >= 3, styles


def test_unknown_category_names_the_known_ones():
    with pytest.raises(ValueError, match="chair.*table"):
        generate("sofa", 0)


@pytest.mark.parametrize("category", CATEGORIES)
def test_canonical_pose_and_base_at_the_bottom(category):
    for seed in SEEDS:
        shape = generate(category, seed)
        lo, hi = shape.vertices.min(axis=0), shape.vertices.max(axis=0)
        assert np.abs((lo + hi) / 2).max() < 1e-6
        assert abs(np.linalg.norm(hi - lo) - 1.0) < 1e-6
        y = shape.sample(5000, seed=1)[:, 1]
        low = (np.quantile(y, 0.05) - lo[1]) / (hi[1] - lo[1])
        # Legs/bases stand on the floor: the lowest 5% of the surface lies in the lower third
        # (chairs; seat undersides sit at 0.3-0.5 of the height) or below the top (tables; the
        # top's underside is above 0.85). `test_bases_stand_between_floor_and_seat` is exact.
        assert low < (0.35 if category == "chair" else 0.8), (seed, shape.style, low)


@pytest.mark.parametrize("category", CATEGORIES)
def test_bases_stand_between_floor_and_seat(category):
    """Every base part lies between the floor (y = 0) and the seat's or top's underside."""
    for style, build in (CHAIR_BASES if category == "chair" else TABLE_BASES).items():
        for seed in range(5):
            rng = np.random.default_rng(seed)
            if category == "chair":
                under = sample_seat(rng, round_seat=seed % 2 == 0, cushion=False)
            else:
                under = sample_top(rng, "round" if style.startswith("pedestal") else "rect")
            y = merge(build(rng, under)).vertices[:, 1]
            assert abs(y.min()) < 1e-9 and y.max() < under.bottom + 1e-9, (style, seed)


@pytest.mark.parametrize("category", CATEGORIES)
def test_recorded_symmetries_are_real(category):
    for seed in _first_seed_of_each_style(category) + [40, 41, 42]:
        shape = generate(category, seed)
        xyz = shape.sample(N_SYM, seed=1).astype(np.float64)
        for normal in shape.symmetry.mirror_normals:
            assert abs(np.linalg.norm(normal) - 1.0) < 1e-9
            assert _chamfer(_reflect(xyz, normal), xyz) < 0.01, (seed, shape.style, normal)
        rotations = shape.rotations_about_up()
        np.testing.assert_allclose(rotations[0], np.eye(3))
        assert len(rotations) == max(shape.symmetry.rotation_order, 1)
        for r in rotations[1:]:
            assert _chamfer(xyz @ r.T, xyz) < 0.01, (seed, shape.style)


@pytest.mark.parametrize("category", CATEGORIES)
def test_symmetries_are_exact_on_the_mesh_vertices(category):
    """Stronger than sampling: each symmetry maps every vertex onto a vertex."""
    for seed in SEEDS:
        shape = generate(category, seed)
        v, tree = shape.vertices, cKDTree(shape.vertices)
        images = [_reflect(v, n) for n in shape.symmetry.mirror_normals]
        images += [v @ r.T for r in shape.rotations_about_up()[1:]]
        for image in images:
            assert tree.query(image)[0].max() < 1e-9, (seed, shape.style)


def test_chairs_mirror_in_x_only_and_face_front():
    for seed in _first_seed_of_each_style("chair"):
        shape = generate_chair(seed)
        assert shape.symmetry.mirror_normals == ((1.0, 0.0, 0.0),)
        assert shape.symmetry.rotation_order == 1
        xyz = shape.sample(5000, seed=1).astype(np.float64)
        # Control: front/back is not a symmetry, and the check above is able to tell.
        assert _chamfer(_reflect(xyz, (0.0, 0.0, 1.0)), xyz) > 0.02, seed
        # The back rises at -z: the upper quarter of the chair lies behind its middle.
        top = xyz[xyz[:, 1] > np.quantile(xyz[:, 1], 0.9)]
        assert top[:, 2].mean() < -0.05, seed


def test_table_symmetry_orders_and_continuous_rotation():
    orders = {generate_table(s).symmetry.rotation_order for s in SEEDS}
    assert orders == {0, 2, 4}
    seed = next(s for s in SEEDS if generate_table(s).symmetry.rotation_order == 0)
    xyz = generate_table(seed).sample(N_SYM, seed=1).astype(np.float64)
    for angle in (0.37, 1.1, 2.9):
        assert _chamfer(xyz @ rot_y(angle).T, xyz) < 0.01


def test_sample_count_dtype_and_bounds():
    shape = generate_table(5)
    xyz = shape.sample(1234)
    assert xyz.shape == (1234, 3) and xyz.dtype == np.float32
    assert shape.sample(0).shape == (0, 3)
    assert np.all(xyz >= shape.vertices.min(axis=0) - 1e-6)
    assert np.all(xyz <= shape.vertices.max(axis=0) + 1e-6)


def test_sample_surface_is_area_weighted_and_rejects_zero_area():
    # Unit square at z = 0 as a fan of four unequal triangles around an off-centre point:
    # uniform on the square means mean (0.5, 0.5) and a quarter of it in x + y < sqrt(0.5).
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.2, 0.3, 0]], dtype=float)
    f = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    xyz = sample_surface(v, f, 40_000, np.random.default_rng(0))
    np.testing.assert_allclose(xyz.mean(axis=0), [0.5, 0.5, 0.0], atol=0.01)
    assert abs((xyz[:, 0] + xyz[:, 1] < np.sqrt(0.5)).mean() - 0.25) < 0.01
    with pytest.raises(ValueError, match="zero total"):
        sample_surface(v, np.array([[0, 0, 1]]), 10, np.random.default_rng(0))


def test_primitives_are_closed_and_outward():
    parts = [
        box((0.1, 0.2, 0.3), (0.5, 0.2, 0.1), rotation=rot_y(0.4)),
        cylinder((0, 0, 0), (0.2, 1.0, 0.1), 0.05, 0.03),
        cylinder((0, 0, 0), (0.2, 1.0, 0.1), 0.05, 0.03, segments=16, level=True),
        cylinder((0, 0, 0), (0, 0.5, 0), 0.1, segments=4, phase=np.pi / 4),
        box((0, 0, 0), (1, 1, 1)).mirrored_x(),
    ]
    for m in parts:
        edges = np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]])
        # Closed and consistently wound: each directed edge once, its reverse exactly once.
        directed = {tuple(e) for e in edges}
        assert len(directed) == len(edges)
        assert all((b, a) in directed for a, b in directed)
        a, b, c = (m.vertices[m.faces[:, i]] for i in range(3))
        volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
        assert volume > 0


def test_write_obj_round_trip(tmp_path):
    shape: Shape = generate_chair(11)
    path = tmp_path / "chair.obj"
    write_obj(shape, path)
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    v = np.array([r[1:] for r in rows if r[0] == "v"], dtype=np.float64)
    f = np.array([r[1:] for r in rows if r[0] == "f"], dtype=np.int64) - 1
    assert v.shape == shape.vertices.shape and f.shape == shape.faces.shape
    np.testing.assert_allclose(v, shape.vertices, atol=1e-8)
    np.testing.assert_array_equal(f, shape.faces)
