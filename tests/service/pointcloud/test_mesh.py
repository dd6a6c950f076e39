"""service.pointcloud.mesh: meshes read through read_point_cloud, sampled on their surface."""

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from service.errors import PointCloudReadError
from service.pointcloud.mesh import sample_mesh
from service.pointcloud.readers import read_point_cloud


def _write_cube(path: Path) -> Path:
    box = o3d.geometry.TriangleMesh.create_box()  # unit cube [0, 1]^3, 12 triangles
    box.compute_triangle_normals()  # the STL writer refuses a mesh without normals
    assert o3d.io.write_triangle_mesh(str(path), box)
    return path


def _distance_to_cube_surface(xyz: np.ndarray) -> np.ndarray:
    """Per point, the distance to the nearest face plane of [0, 1]^3, or inf outside the cube."""
    inside = np.all((xyz > -1e-6) & (xyz < 1 + 1e-6), axis=1)
    to_plane = np.minimum(np.abs(xyz), np.abs(xyz - 1)).min(axis=1)
    return np.where(inside, to_plane, np.inf)


# --------------------------------------------------------------------------------------------
# Meshes
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".obj", ".off", ".stl", ".ply"])
def test_mesh_samples_lie_on_the_surface(tmp_path, suffix):
    path = _write_cube(tmp_path / f"cube{suffix}")
    xyz = read_point_cloud(path, mesh_points=3000, seed=1)
    assert xyz.shape == (3000, 3) and xyz.dtype == np.float32
    assert _distance_to_cube_surface(xyz).max() < 1e-5
    # Area-weighted: each of the 6 equal faces gets about 1/6 of the points.
    on_face = [np.sum(np.abs(xyz[:, axis] - side) < 1e-5) for axis in range(3) for side in (0, 1)]
    assert min(on_face) > 3000 / 6 * 0.8


@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_mesh_sampling_is_deterministic_per_seed(tmp_path, suffix):
    path = _write_cube(tmp_path / f"cube{suffix}")
    first = read_point_cloud(path, mesh_points=500, seed=3)
    np.testing.assert_array_equal(first, read_point_cloud(path, mesh_points=500, seed=3))
    assert not np.array_equal(first, read_point_cloud(path, mesh_points=500, seed=4))


def test_sample_mesh_uniform_on_a_triangle():
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]])
    xyz = sample_mesh(vertices, np.array([[0, 1, 2], [3, 3, 3]]), 20000, seed=0)
    assert np.all(xyz[:, 2] == 0) and np.all(xyz[:, :2] >= 0) and np.all(xyz.sum(axis=1) <= 1)
    # The centroid of a uniform distribution on the triangle is its centroid (1/3, 1/3).
    np.testing.assert_allclose(xyz[:, :2].mean(axis=0), [1 / 3, 1 / 3], atol=0.01)


def test_sample_mesh_rejects_bad_faces():
    vertices = np.zeros((3, 3))
    with pytest.raises(ValueError, match="outside 0..2"):
        sample_mesh(vertices, np.array([[0, 1, 3]]), 10)
    with pytest.raises(ValueError, match="no faces"):
        sample_mesh(vertices, np.empty((0, 3), dtype=int), 10)


def test_mesh_of_zero_area(tmp_path):
    path = tmp_path / "flat.off"
    path.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n2 0 0\n3 0 1 2\n")
    with pytest.raises(PointCloudReadError, match="flat.off.*zero surface area"):
        read_point_cloud(path)


def test_mesh_without_vertices_or_faces(tmp_path):
    path = tmp_path / "junk.obj"
    path.write_text("this is not a mesh\n")
    with pytest.raises(PointCloudReadError, match="junk.obj.*no vertices and no faces"):
        read_point_cloud(path)


def test_invalid_mesh_points():
    with pytest.raises(ValueError, match="mesh_points"):
        read_point_cloud("cube.obj", mesh_points=0)


def test_truncated_mesh_ply(tmp_path):
    path = _write_cube(tmp_path / "cube.ply")
    raw = path.read_bytes()
    path.write_bytes(raw[:-10])  # cuts into the last face
    with pytest.raises(PointCloudReadError, match="cube.ply.*truncated"):
        read_point_cloud(path)
