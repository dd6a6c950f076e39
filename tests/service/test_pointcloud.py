"""service.pointcloud: validation, every file format, clear errors, mesh sampling, voxel grid."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from service.errors import InvalidPointCloud, PointCloudReadError, TooManyPoints
from service.pointcloud import (
    SUPPORTED_SUFFIXES,
    as_points,
    read_point_cloud,
    read_point_cloud_bytes,
    sample_mesh,
    voxel_downsample,
)

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def cloud() -> np.ndarray:
    """A known (200, 3) cloud with negative and non-integer coordinates."""
    return np.random.default_rng(7).uniform(-2.0, 3.0, size=(200, 3))


def _o3d_cloud(xyz: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))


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


def _chop(path: Path, keep: float) -> Path:
    raw = path.read_bytes()
    path.write_bytes(raw[: int(len(raw) * keep)])
    return path


# --------------------------------------------------------------------------------------------
# as_points
# --------------------------------------------------------------------------------------------


def test_as_points_accepts_lists_and_returns_float32_contiguous_copy():
    data = np.arange(60, dtype=np.float64).reshape(20, 3)[:, ::-1]  # non-contiguous view
    out = as_points(data)
    assert out.dtype == np.float32 and out.flags.c_contiguous and out.shape == (20, 3)
    np.testing.assert_array_equal(out, data)
    out[0, 0] = -1
    assert data[0, 0] != -1  # a copy, never a view of the caller's array
    assert as_points(data.tolist()).shape == (20, 3)
    assert as_points(np.ones((16, 3), dtype=np.int32)).dtype == np.float32


@pytest.mark.parametrize(
    ("data", "exc", "match"),
    [
        (np.zeros((10, 2)), InvalidPointCloud, r"\(N, 3\) array of numbers; got shape \(10, 2\)"),
        (np.zeros(30), InvalidPointCloud, r"got shape \(30,\)"),
        ([[1, 2, 3], [4, 5]] * 10, InvalidPointCloud, "rows have different lengths"),
        ([[1, 2, "x"]] * 20, InvalidPointCloud, "must contain only numbers"),
        ([[1, 2, None]] * 20, InvalidPointCloud, "must contain only numbers"),
        (np.ones((20, 3), dtype=bool), InvalidPointCloud, "must contain only numbers"),
        (np.zeros((2, 3)), InvalidPointCloud, "points has 2 points; at least 16 are needed"),
        ([], InvalidPointCloud, "has 0 points"),
        (np.full((20, 3), 1e30), InvalidPointCloud, r"coordinates up to 1e\+30 are implausible"),
    ],
)
def test_as_points_rejects(data, exc, match):
    with pytest.raises(exc, match=match):
        as_points(data)


def test_as_points_reports_first_non_finite_row():
    xyz = np.zeros((20, 3))
    xyz[3, 1] = np.nan
    xyz[9, 0] = np.inf
    with pytest.raises(InvalidPointCloud, match=r"NaN or infinite values \(first at row 3\)"):
        as_points(xyz)


def test_as_points_limits_and_name():
    with pytest.raises(TooManyPoints, match="points has 1000001 points; the limit is 1000000"):
        as_points(np.zeros((1_000_001, 3)), max_points=1_000_000)
    assert as_points(np.zeros((1000, 3)), max_points=1000).shape == (1000, 3)
    assert as_points(np.zeros((1, 3)), min_points=1).shape == (1, 3)
    with pytest.raises(InvalidPointCloud, match="^query has 3 points"):
        as_points(np.zeros((3, 3)), name="query")


# --------------------------------------------------------------------------------------------
# Point-cloud formats round-trip
# --------------------------------------------------------------------------------------------


def test_supported_suffixes():
    expected = {".npy", ".ply", ".pcd", ".xyz", ".pts", ".obj", ".off", ".stl"}
    assert set(SUPPORTED_SUFFIXES) == expected


def test_npy_round_trip_and_extra_columns(tmp_path, cloud):
    np.save(tmp_path / "a.npy", cloud)
    out = read_point_cloud(tmp_path / "a.npy")
    assert out.dtype == np.float32 and out.flags.c_contiguous
    np.testing.assert_allclose(out, cloud, atol=1e-6)
    with_normals = np.hstack([cloud, np.ones_like(cloud)])
    np.save(tmp_path / "n.npy", with_normals)
    np.testing.assert_allclose(read_point_cloud(str(tmp_path / "n.npy")), cloud, atol=1e-6)


@pytest.mark.parametrize("delimiter", [" ", "\t", ",", ", "])
def test_xyz_round_trip(tmp_path, cloud, delimiter):
    path = tmp_path / "a.xyz"
    np.savetxt(path, cloud, delimiter=delimiter, header="x y z", comments="# ")
    np.testing.assert_allclose(read_point_cloud(path), cloud, atol=1e-6)


def test_xyz_extra_columns_and_comments(tmp_path, cloud):
    rows = [f"{x} {y} {z} 0.5 255 0 0" for x, y, z in cloud]
    rows.insert(0, "// exported by a scanner")
    rows.insert(5, "# a comment in the middle")
    rows.insert(9, "")
    (tmp_path / "a.xyz").write_text("\n".join(rows) + "\n")
    np.testing.assert_allclose(read_point_cloud(tmp_path / "a.xyz"), cloud, atol=1e-6)


def test_pts_with_count_line(tmp_path, cloud):
    body = "\n".join(f"{x} {y} {z} 17" for x, y, z in cloud)
    (tmp_path / "a.pts").write_text(f"{len(cloud)}\n{body}\n")
    np.testing.assert_allclose(read_point_cloud(tmp_path / "a.pts"), cloud, atol=1e-6)
    (tmp_path / "b.pts").write_text(f"# header\n{len(cloud)}\n{body}\n")
    np.testing.assert_allclose(read_point_cloud(tmp_path / "b.pts"), cloud, atol=1e-6)


@pytest.mark.parametrize("suffix", [".pcd", ".ply"])
@pytest.mark.parametrize("ascii_", [False, True])
def test_open3d_cloud_round_trip(tmp_path, cloud, suffix, ascii_):
    path = tmp_path / f"a{suffix}"
    assert o3d.io.write_point_cloud(str(path), _o3d_cloud(cloud), write_ascii=ascii_)
    np.testing.assert_allclose(read_point_cloud(path), cloud, atol=1e-5)


def test_suffix_is_case_insensitive(tmp_path, cloud):
    path = tmp_path / "A.PLY"
    assert o3d.io.write_point_cloud(str(path), _o3d_cloud(cloud))
    np.testing.assert_allclose(read_point_cloud(path), cloud, atol=1e-6)
    np.save(tmp_path / "b.npy", cloud)
    (tmp_path / "b.npy").rename(tmp_path / "B.NPY")
    np.testing.assert_allclose(read_point_cloud(tmp_path / "B.NPY"), cloud, atol=1e-6)


def test_read_point_cloud_bytes(tmp_path, cloud):
    path = tmp_path / "a.ply"
    assert o3d.io.write_point_cloud(str(path), _o3d_cloud(cloud))
    data = path.read_bytes()
    np.testing.assert_allclose(read_point_cloud_bytes(data, ".ply"), cloud, atol=1e-6)
    np.testing.assert_allclose(read_point_cloud_bytes(data, "PLY"), cloud, atol=1e-6)
    with pytest.raises(PointCloudReadError, match="unsupported file type"):
        read_point_cloud_bytes(data, "/../x")
    with pytest.raises(PointCloudReadError, match="upload.ply is empty"):
        read_point_cloud_bytes(b"", ".ply")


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


# --------------------------------------------------------------------------------------------
# Read errors
# --------------------------------------------------------------------------------------------


def test_missing_file(tmp_path):
    with pytest.raises(PointCloudReadError, match="nope.ply does not exist"):
        read_point_cloud(tmp_path / "nope.ply")


def test_directory(tmp_path):
    (tmp_path / "d.ply").mkdir()
    with pytest.raises(PointCloudReadError, match="is not a file"):
        read_point_cloud(tmp_path / "d.ply")


def test_unsupported_suffix_lists_supported(tmp_path):
    (tmp_path / "a.txt").write_text("1 2 3\n")
    with pytest.raises(PointCloudReadError, match=r"unsupported file type '\.txt'.*\.npy, \.ply"):
        read_point_cloud(tmp_path / "a.txt")
    (tmp_path / "noext").write_text("1 2 3\n")
    with pytest.raises(PointCloudReadError, match="no suffix"):
        read_point_cloud(tmp_path / "noext")


@pytest.mark.parametrize("suffix", SUPPORTED_SUFFIXES)
def test_empty_file(tmp_path, suffix):
    (tmp_path / f"e{suffix}").write_bytes(b"")
    with pytest.raises(PointCloudReadError, match=f"e\\{suffix} is empty"):
        read_point_cloud(tmp_path / f"e{suffix}")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1 2 3\n4 five 6\n", r"a.xyz.*line 2: 'five' is not a number"),
        ("1 2 3\n4 5\n", r"a.xyz.*line 2 has 2 value\(s\)"),
        ("# only a comment\n\n", "a.xyz.*no x y z lines"),
        ("\x00\x01\x02binary\xff\n", "a.xyz"),
    ],
)
def test_bad_text(tmp_path, text, match):
    (tmp_path / "a.xyz").write_text(text, encoding="latin-1")
    with pytest.raises(PointCloudReadError, match=match):
        read_point_cloud(tmp_path / "a.xyz")


def test_truncated_npy(tmp_path, cloud):
    path = tmp_path / "a.npy"
    np.save(path, cloud)
    _chop(path, 0.5)
    with pytest.raises(PointCloudReadError, match="a.npy.*not a valid .npy file"):
        read_point_cloud(path)


def test_npy_with_objects_is_refused(tmp_path):
    np.save(tmp_path / "o.npy", np.array([{"x": 1}] * 20, dtype=object), allow_pickle=True)
    with pytest.raises(PointCloudReadError, match="o.npy"):
        read_point_cloud(tmp_path / "o.npy")


def test_npy_wrong_shape(tmp_path):
    np.save(tmp_path / "a.npy", np.zeros((10, 2)))
    with pytest.raises(InvalidPointCloud, match=r"a.npy must be an \(N, 3\).*got shape \(10, 2\)"):
        read_point_cloud(tmp_path / "a.npy")


def test_npy_nan_rows(tmp_path, cloud):
    cloud[5] = np.nan
    np.save(tmp_path / "a.npy", cloud)
    with pytest.raises(InvalidPointCloud, match=r"a.npy contain NaN.*first at row 5"):
        read_point_cloud(tmp_path / "a.npy")


def test_nan_rows_in_ply_are_reported_not_dropped(tmp_path, cloud):
    cloud[7] = np.nan
    assert o3d.io.write_point_cloud(str(tmp_path / "a.ply"), _o3d_cloud(cloud))
    with pytest.raises(InvalidPointCloud, match="first at row 7"):
        read_point_cloud(tmp_path / "a.ply")


def test_file_point_limits(tmp_path, cloud):
    np.save(tmp_path / "a.npy", cloud[:5])
    with pytest.raises(InvalidPointCloud, match="has 5 points; at least 16 are needed"):
        read_point_cloud(tmp_path / "a.npy")
    np.save(tmp_path / "b.npy", cloud)
    with pytest.raises(TooManyPoints, match="has 200 points; the limit is 100"):
        read_point_cloud(tmp_path / "b.npy", max_points=100)


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
@pytest.mark.parametrize("ascii_", [False, True])
def test_truncated_cloud(tmp_path, cloud, suffix, ascii_):
    path = tmp_path / f"a{suffix}"
    assert o3d.io.write_point_cloud(str(path), _o3d_cloud(cloud), write_ascii=ascii_)
    _chop(path, 0.6)
    with pytest.raises(PointCloudReadError, match=f"a\\{suffix}.*truncated"):
        read_point_cloud(path)


def test_truncated_ascii_last_line(tmp_path, cloud):
    path = tmp_path / "a.ply"
    assert o3d.io.write_point_cloud(str(path), _o3d_cloud(cloud), write_ascii=True)
    text = path.read_text().rstrip()
    path.write_text(text[: text.rfind(" ")])  # the last vertex loses its z
    with pytest.raises(PointCloudReadError, match="last line is incomplete"):
        read_point_cloud(path)


def test_truncated_mesh_ply(tmp_path):
    path = _write_cube(tmp_path / "cube.ply")
    raw = path.read_bytes()
    path.write_bytes(raw[:-10])  # cuts into the last face
    with pytest.raises(PointCloudReadError, match="cube.ply.*truncated"):
        read_point_cloud(path)


@pytest.mark.parametrize(
    ("name", "content", "match"),
    [
        ("g.ply", b"garbage\n1 2 3\n", "not a PLY file"),
        ("g.ply", b"ply\nformat ascii 1.0\nelement vertex many\nend_header\n", "malformed PLY"),
        ("g.ply", b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n", "no points"),
        ("g.pcd", b"garbage\n1 2 3\n", "not a PCD file"),
        ("g.pcd", b"VERSION 0.7\nFIELDS a\nSIZE 4\nTYPE F\nCOUNT 1\nPOINTS 1\nDATA ascii\n1\n", ""),
    ],
)
def test_garbage_ply_pcd(tmp_path, name, content, match):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(PointCloudReadError, match=f"{name}.*{match}"):
        read_point_cloud(tmp_path / name)


def test_open3d_exceptions_are_wrapped(tmp_path, cloud, monkeypatch):
    assert o3d.io.write_point_cloud(str(tmp_path / "a.pcd"), _o3d_cloud(cloud))

    def boom(*args, **kwargs):
        raise RuntimeError("[Open3D Error] something inside open3d")

    monkeypatch.setattr(o3d.io, "read_point_cloud", boom)
    with pytest.raises(PointCloudReadError, match="cannot read a.pcd: .*inside open3d"):
        read_point_cloud(tmp_path / "a.pcd")


def test_import_does_not_load_open3d():
    code = "import sys, service.pointcloud; sys.exit('open3d' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], cwd=REPO).returncode == 0


# --------------------------------------------------------------------------------------------
# voxel_downsample
# --------------------------------------------------------------------------------------------


def test_voxel_points_in_one_voxel_merge_to_their_mean():
    xyz = np.array([[0.1, 0.1, 0.1], [0.3, 0.2, 0.4], [1.5, 0.2, 0.2], [1.7, 0.4, 0.0]])
    out = voxel_downsample(xyz, 1.0)
    assert out.dtype == np.float32 and out.shape == (2, 3)
    np.testing.assert_allclose(out, [[0.2, 0.15, 0.25], [1.6, 0.3, 0.1]], atol=1e-6)


def test_voxel_count_equals_occupied_voxels_and_is_sorted(cloud):
    size = 0.5
    keys = np.floor(cloud / size).astype(np.int64)
    expected = np.unique(keys, axis=0)
    out = voxel_downsample(cloud, size)
    assert len(out) == len(expected)
    # Each output point is the mean of its voxel, so it stays in that voxel, in sorted order.
    np.testing.assert_array_equal(np.floor(out.astype(np.float64) / size), expected)


def test_voxel_is_deterministic_and_order_independent(cloud):
    out = voxel_downsample(cloud, 0.3)
    np.testing.assert_array_equal(out, voxel_downsample(cloud, 0.3))
    shuffled = cloud[np.random.default_rng(1).permutation(len(cloud))]
    np.testing.assert_allclose(voxel_downsample(shuffled, 0.3), out, atol=1e-6)


def test_voxel_huge_extent_falls_back_to_row_unique():
    xyz = np.array([[0.0, 0, 0], [1e5, 1e5, 1e5], [1.5e-6, 0, 0]])
    out = voxel_downsample(xyz, 1e-6)  # extent 1e11 per axis: no single-int64 key
    np.testing.assert_allclose(out, [[0, 0, 0], [1.5e-6, 0, 0], [1e5, 1e5, 1e5]])


@pytest.mark.parametrize("size", [0, -1.0, float("nan")])
def test_voxel_rejects_bad_size(cloud, size):
    with pytest.raises(ValueError, match="voxel_size must be > 0"):
        voxel_downsample(cloud, size)


def test_voxel_empty_and_bad_shape():
    assert voxel_downsample(np.empty((0, 3)), 0.1).shape == (0, 3)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        voxel_downsample(np.zeros((4, 2)), 0.1)
