"""Point-cloud and mesh files read into xyz (N, 3) float32, the reader chosen by suffix.

.npy and x y z text (.xyz, .pts) are read here; .ply and .pcd have their headers checked
(headers.py) before open3d reads them (mesh.py), which also reads and samples meshes. Every
cloud read goes through as_points once, named after its file.
"""

from __future__ import annotations

import io
import re
import tempfile
import warnings
from pathlib import Path, PurePath
from typing import Any

import numpy as np

from service.errors import CorsairError, PointCloudReadError
from service.pointcloud.headers import check_pcd, check_ply
from service.pointcloud.mesh import read_o3d_cloud, read_o3d_mesh, sample_mesh
from service.pointcloud.validation import as_points

SUPPORTED_SUFFIXES = (".npy", ".ply", ".pcd", ".xyz", ".pts", ".obj", ".off", ".stl")
_COMMENT = re.compile(r"(#|//).*")
_SEPARATORS = re.compile(r"[,\s]+")
_UNSAFE = re.compile(r"[^\w.-]")


def read_point_cloud(
    path: str | Path,
    *,
    mesh_points: int = 20000,
    seed: int = 0,
    min_points: int = 16,
    max_points: int | None = None,
) -> np.ndarray:
    """Read xyz (N, 3) float32 from a point-cloud or mesh file, chosen by suffix (any case).

    Meshes (.obj/.off/.stl, and .ply files with faces) give `mesh_points` points sampled
    uniformly on the surface, reproducibly for a given `seed`. Units are the file's.
    Raises PointCloudReadError naming the file for anything unreadable, then the errors of
    `as_points` for a cloud that was read but is unusable.
    """
    if mesh_points < 1:
        raise ValueError(f"mesh_points must be >= 1; got {mesh_points}")
    path = Path(path)
    suffix = _check_file(path)
    try:
        xyz = _read_by_suffix(path, suffix, mesh_points, seed)
    except (CorsairError, ImportError, MemoryError):
        raise  # ours already say what is wrong; a missing open3d is a deployment bug, not input
    except Exception as exc:  # open3d and numpy raise bare RuntimeError, ValueError, EOFError...
        raise PointCloudReadError(f"cannot read {path.name}: {exc}") from exc
    return as_points(
        xyz, min_points=min_points, max_points=max_points, name=f"points in {path.name}"
    )


def read_point_cloud_bytes(
    data: bytes, suffix: str, name: str | None = None, **kw: Any
) -> np.ndarray:
    """`read_point_cloud` for an upload: `data` is the file's content, `suffix` e.g. ".ply";
    `name`, the uploaded file's name, is what errors call it (default "upload")."""
    suffix = _normalize_suffix(suffix, name or "upload")
    with tempfile.TemporaryDirectory(prefix="corsair-upload-") as tmp:
        # The name errors will show, not the temp path: the upload's own, made safe as a file
        # name in the private folder (no separators, no leading dot, bounded).
        stem = _UNSAFE.sub("_", PurePath(name or "upload").stem)[:100].lstrip(".") or "upload"
        path = Path(tmp) / f"{stem}{suffix}"
        path.write_bytes(data)
        return read_point_cloud(path, **kw)


def _normalize_suffix(suffix: str, label: str) -> str:
    """'PLY' or '.Ply' -> '.ply'; PointCloudReadError for a suffix we cannot read."""
    normalized = suffix.lower() if suffix.startswith(".") else f".{suffix.lower()}"
    if normalized not in SUPPORTED_SUFFIXES:
        raise PointCloudReadError(
            f"{label}: unsupported file type {suffix or '(no suffix)'!r}; "
            f"supported: {', '.join(SUPPORTED_SUFFIXES)}"
        )
    return normalized


def _check_file(path: Path) -> str:
    """The lower-case suffix of an existing, non-empty file with a supported suffix."""
    suffix = _normalize_suffix(path.suffix, path.name)
    if not path.exists():
        raise PointCloudReadError(f"{path} does not exist")
    if not path.is_file():
        raise PointCloudReadError(f"{path} is not a file")
    if path.stat().st_size == 0:
        raise PointCloudReadError(f"{path.name} is empty")
    return suffix


def _read_by_suffix(path: Path, suffix: str, mesh_points: int, seed: int) -> np.ndarray:
    """Raw (N, 3) coordinates, not yet validated. Raises ValueError saying what is wrong."""
    if suffix == ".npy":
        return _read_npy(path)
    if suffix in (".xyz", ".pts"):
        return _read_text(path, skip_count_line=suffix == ".pts")
    if suffix == ".pcd":
        check_pcd(path.read_bytes())
        return read_o3d_cloud(path, "pcd")
    if suffix == ".ply" and not check_ply(path.read_bytes()):
        return read_o3d_cloud(path, "ply")
    vertices, triangles = read_o3d_mesh(path)
    if len(triangles) == 0:
        return vertices  # a mesh file holding only vertices is a point cloud
    return sample_mesh(vertices, triangles, mesh_points, seed)


def _read_npy(path: Path) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, EOFError, OSError) as exc:
        raise ValueError(f"not a valid .npy file (truncated or corrupt: {exc})") from exc
    if not isinstance(arr, np.ndarray):
        raise ValueError("not a single .npy array (an .npz archive?)")
    if arr.ndim == 2 and arr.shape[1] > 3:
        return arr[:, :3]  # extra columns are normals, colors or intensity
    return arr


def _read_text(path: Path, *, skip_count_line: bool) -> np.ndarray:
    """x y z per line (spaces, tabs or commas); extra columns and # or // comments ignored."""
    text = path.read_text(encoding="utf-8", errors="replace")
    if skip_count_line:
        text = _drop_count_line(text)
    # Comment stripping doubles np.loadtxt's time, so it is only asked for when needed.
    comments = ("#", "//") if "#" in text or "//" in text else None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy warns instead of failing on an empty file
            xyz = np.loadtxt(
                io.StringIO(text.replace(",", " ")), usecols=(0, 1, 2), comments=comments, ndmin=2
            )
    except ValueError as exc:
        raise ValueError(_first_bad_line(text) or str(exc)) from exc
    if xyz.size == 0:
        raise ValueError("no x y z lines found")
    return xyz


def _drop_count_line(text: str) -> str:
    """Blank out a leading point-count line (a lone integer), which many .pts writers add."""
    offset = 0
    for line in io.StringIO(text):  # lazily: only up to the first data line
        content = _COMMENT.sub("", line).strip()
        if content:
            if content.isdigit():
                return text[:offset] + "\n" + text[offset + len(line) :]  # keep line numbers
            return text
        offset += len(line)
    return text


def _first_bad_line(text: str) -> str | None:
    """A message naming the first line that is not x y z numbers (slow; for errors only)."""
    for number, line in enumerate(text.splitlines(), start=1):
        content = _COMMENT.sub("", line).strip()
        if not content:
            continue
        values = _SEPARATORS.split(content)
        if len(values) < 3:
            return f"line {number} has {len(values)} value(s); x y z are needed: {line[:60]!r}"
        for value in values[:3]:
            try:
                float(value)
            except ValueError:
                return f"line {number}: {value[:40]!r} is not a number"
    return None
