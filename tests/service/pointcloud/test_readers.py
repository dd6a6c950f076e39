"""service.pointcloud.readers: every file format, by suffix, and clear errors for broken
files (the PLY/PCD header checks of headers.py among them)."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from service.errors import InvalidPointCloud, PointCloudReadError, TooManyPoints
from service.pointcloud.readers import (
    SUPPORTED_SUFFIXES,
    read_point_cloud,
    read_point_cloud_bytes,
)

REPO = Path(__file__).resolve().parents[3]


def _o3d_cloud(xyz: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))


def _chop(path: Path, keep: float) -> Path:
    raw = path.read_bytes()
    path.write_bytes(raw[: int(len(raw) * keep)])
    return path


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
    code = (  # readers imports every other module of the package but voxels
        "import sys, service.pointcloud.readers, service.pointcloud.voxels; "
        "sys.exit('open3d' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", code], cwd=REPO).returncode == 0


@pytest.mark.parametrize(
    "name,shown",
    [
        ("scan.ply", "scan.ply"),
        ("../../etc/passwd.ply", "passwd.ply"),
        ("my scan (1).ply", "my_scan__1_.ply"),
        (".hidden.ply", "hidden.ply"),
        ("", "upload.ply"),
    ],
)
def test_an_upload_is_named_by_its_own_file_name_made_safe(name, shown):
    with pytest.raises(PointCloudReadError, match=re.escape(f"{shown} is empty")):
        read_point_cloud_bytes(b"", ".ply", name or None)
