"""Point clouds in and out of files: validation, reading by suffix, mesh sampling, voxel grids.

Every cloud leaving this module is xyz (N, 3) float32, C-contiguous, in the file's (the caller's)
units. Readers check what open3d does not: open3d only logs a warning on a broken file and returns
an empty or zero-padded cloud, so truncation and emptiness are detected here.
"""

from __future__ import annotations

import io
import numbers
import re
import tempfile
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.errors import CorsairError, InvalidPointCloud, PointCloudReadError, TooManyPoints

SUPPORTED_SUFFIXES = (".npy", ".ply", ".pcd", ".xyz", ".pts", ".obj", ".off", ".stl")
# Beyond this a coordinate is almost surely a unit mix-up (mm read as km) or garbage, and float32
# would keep too few significant digits for registration at millimetre scale.
MAX_ABS_COORDINATE = 1e6
_COMMENT = re.compile(r"(#|//).*")
_SEPARATORS = re.compile(r"[,\s]+")


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


def as_points(
    data: Any, *, min_points: int = 16, max_points: int | None = None, name: str = "points"
) -> np.ndarray:
    """Validate array-like `data` into a new xyz (N, 3) float32 C-contiguous array.

    `name` starts every error message. Raises InvalidPointCloud (shape, dtype, NaN/inf,
    implausible magnitude, fewer than `min_points`) or TooManyPoints (more than `max_points`).
    """
    arr = _as_numeric_array(data, name)
    if arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, 3)  # `[]` is an empty cloud, not a shape error
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidPointCloud(
            f"{name} must be an (N, 3) array of numbers; got shape {tuple(arr.shape)}"
        )
    _check_count(len(arr), min_points, max_points, name)
    values = arr.astype(np.float64, copy=False)  # float64: ints and huge values compare exactly
    _check_finite(values, name)
    return np.array(values, dtype=np.float32, order="C")


def _as_numeric_array(data: Any, name: str) -> np.ndarray:
    """`data` as a numpy array of a real numeric dtype (bool and strings are not coordinates)."""
    try:
        arr = np.asarray(data)
    except ValueError as exc:  # numpy refuses ragged nested sequences
        raise InvalidPointCloud(
            f"{name} must be an (N, 3) array of numbers; rows have different lengths"
        ) from exc
    if arr.dtype.kind == "O":  # mixed Python objects; astype would turn None into NaN
        if not all(_is_real(v) for v in arr.flat):
            raise InvalidPointCloud(f"{name} must contain only numbers")
        arr = arr.astype(np.float64)
    if arr.dtype.kind not in "iuf":
        raise InvalidPointCloud(f"{name} must contain only numbers")
    return arr


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _check_count(n: int, min_points: int, max_points: int | None, name: str) -> None:
    if max_points is not None and n > max_points:
        raise TooManyPoints(f"{name} has {n} points; the limit is {max_points}")
    if n < min_points:
        raise InvalidPointCloud(f"{name} has {n} points; at least {min_points} are needed")


def _check_finite(values: np.ndarray, name: str) -> None:
    finite = np.isfinite(values).all(axis=1)
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0])
        raise InvalidPointCloud(f"{name} contain NaN or infinite values (first at row {row})")
    largest = float(np.abs(values).max()) if values.size else 0.0
    if largest > MAX_ABS_COORDINATE:
        raise InvalidPointCloud(
            f"{name}: coordinates up to {largest:.3g} are implausible "
            f"(limit 1e6 in the caller's units)"
        )


# --------------------------------------------------------------------------------------------
# Reading files
# --------------------------------------------------------------------------------------------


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


def read_point_cloud_bytes(data: bytes, suffix: str, **kw: Any) -> np.ndarray:
    """`read_point_cloud` for an upload: `data` is the file's content, `suffix` e.g. ".ply"."""
    suffix = _normalize_suffix(suffix, "upload")
    with tempfile.TemporaryDirectory(prefix="corsair-upload-") as tmp:
        path = Path(tmp) / f"upload{suffix}"  # the name errors will show, not the temp path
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
        _check_pcd(path.read_bytes())
        return _read_o3d_cloud(path, "pcd")
    if suffix == ".ply" and not _check_ply(path.read_bytes()):
        return _read_o3d_cloud(path, "ply")
    vertices, triangles = _read_o3d_mesh(path)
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


# --------------------------------------------------------------------------------------------
# Header checks: open3d returns zero-padded clouds for truncated PLY and ASCII PCD files
# --------------------------------------------------------------------------------------------

_PLY_TYPE_SIZES = {
    **dict.fromkeys(("char", "uchar", "int8", "uint8"), 1),
    **dict.fromkeys(("short", "ushort", "int16", "uint16"), 2),
    **dict.fromkeys(("int", "uint", "int32", "uint32", "float", "float32"), 4),
    **dict.fromkeys(("double", "float64"), 8),
}


@dataclass
class _PlyElement:
    """One `element` of a PLY header, with the least bytes / tokens one record can take."""

    name: str
    count: int
    min_bytes: int = 0
    min_tokens: int = 0


def _check_ply(raw: bytes) -> bool:
    """Whether the PLY is a mesh (has faces); ValueError if its header or body is broken."""
    fmt, elements, body_start = _parse_ply_header(raw)
    body = raw[body_start:]
    if fmt == "ascii":
        records = [e for e in elements if e.count > 0]
        last_tokens = records[-1].min_tokens if records else 0
        _check_ascii_body(body, sum(e.count for e in elements), last_tokens)
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        _check_binary_body(body, sum(e.count * e.min_bytes for e in elements))
    else:
        raise ValueError(f"unknown PLY format {fmt!r}")
    return any(e.name == "face" and e.count > 0 for e in elements)


def _parse_ply_header(raw: bytes) -> tuple[str, list[_PlyElement], int]:
    """(format, elements, offset of the first data byte)."""
    end = raw.find(b"end_header", 0, 1 << 16)
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError("not a PLY file (no 'ply' ... 'end_header' header)")
    newline = raw.find(b"\n", end)
    body_start = len(raw) if newline < 0 else newline + 1
    fmt, elements = "", []
    for line in raw[:end].decode("ascii", "replace").splitlines()[1:]:
        words = line.split()
        try:
            if words and words[0] == "format":
                fmt = words[1]
            elif words and words[0] == "element":
                elements.append(_PlyElement(words[1], int(words[2])))
            elif words and words[0] == "property":
                _add_ply_property(elements[-1], words)
        except (IndexError, KeyError, ValueError) as exc:
            raise ValueError(f"malformed PLY header line {line.strip()!r}") from exc
    return fmt, elements, body_start


def _add_ply_property(element: _PlyElement, words: list[str]) -> None:
    """Grow the element's minimal record size by one `property [list T T] TYPE NAME` line."""
    if words[1] != "list":
        element.min_bytes += _PLY_TYPE_SIZES[words[1]]
        element.min_tokens += 1
        return
    items = 3 if element.name == "face" else 0  # a face has at least three corners
    element.min_bytes += _PLY_TYPE_SIZES[words[2]] + items * _PLY_TYPE_SIZES[words[3]]
    element.min_tokens += 1 + items


def _check_pcd(raw: bytes) -> None:
    """ValueError if a PCD header is missing or its ASCII/binary body is shorter than declared."""
    header, body_start = _parse_pcd_header(raw)
    try:
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(header.get("FIELDS", [])))]
        sizes = [int(s) for s in header.get("SIZE", [])]
        points = int(header["POINTS"][0]) if "POINTS" in header else 0
    except (IndexError, ValueError) as exc:
        raise ValueError("malformed PCD header (COUNT, SIZE or POINTS)") from exc
    data = header["DATA"][0].lower() if header["DATA"] else ""
    if data == "ascii":
        _check_ascii_body(raw[body_start:], points, sum(counts))
    elif data == "binary" and len(sizes) == len(counts):
        stride = sum(s * c for s, c in zip(sizes, counts, strict=True))
        _check_binary_body(raw[body_start:], points * stride)


def _parse_pcd_header(raw: bytes) -> tuple[dict[str, list[str]], int]:
    """({KEY: values} up to and including DATA, offset of the first data byte)."""
    header: dict[str, list[str]] = {}
    offset = 0
    for line in raw[: 1 << 16].split(b"\n"):
        offset += len(line) + 1
        words = line.decode("ascii", "replace").split()
        if not words or words[0].startswith("#"):
            continue
        header[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            return header, min(offset, len(raw))
    raise ValueError("not a PCD file (the header has no DATA line)")


def _check_ascii_body(body: bytes, rows: int, last_min_tokens: int) -> None:
    text = body.rstrip()
    lines = text.count(b"\n") + 1 if text else 0
    if lines < rows:
        raise ValueError(f"file is truncated: the header declares {rows} rows, the data {lines}")
    last = text[text.rfind(b"\n") + 1 :].split()
    if lines == rows and len(last) < last_min_tokens:
        raise ValueError("file is truncated: the last line is incomplete")


def _check_binary_body(body: bytes, min_bytes: int) -> None:
    if len(body) < min_bytes:
        raise ValueError(
            f"file is truncated: the header declares at least {min_bytes} data bytes, "
            f"the file has {len(body)}"
        )


# --------------------------------------------------------------------------------------------
# open3d readers and mesh sampling
# --------------------------------------------------------------------------------------------


@contextmanager
def _open3d_quiet() -> Iterator[Any]:
    """open3d, imported lazily (it is slow to import), with its warnings off: we report errors."""
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        yield o3d


def _read_o3d_cloud(path: Path, fmt: str) -> np.ndarray:
    with _open3d_quiet() as o3d:
        # NaN/inf points are kept so that as_points reports them instead of silently dropping.
        cloud = o3d.io.read_point_cloud(
            str(path), format=fmt, remove_nan_points=False, remove_infinite_points=False
        )
    xyz = np.asarray(cloud.points, dtype=np.float64)
    if len(xyz) == 0:
        raise ValueError(f"no points could be read (not a valid .{fmt} point cloud)")
    return xyz


def _read_o3d_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, triangles (F, 3) int64) of a mesh file."""
    with _open3d_quiet() as o3d:
        mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.triangles, dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0:
        raise ValueError("the mesh has no vertices and no faces (not a valid mesh file)")
    return vertices, triangles


def sample_mesh(vertices: np.ndarray, triangles: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """`n` points (n, 3) float64 uniform on a triangle mesh's surface, reproducible per `seed`.

    vertices: (V, 3); triangles: (F, 3) vertex indices. Triangles are picked with probability
    proportional to area, then a point is drawn uniformly inside each (sqrt barycentric trick).
    ValueError for bad indices, non-finite vertices or a mesh of zero area.
    """
    corners = _triangle_corners(vertices, triangles)
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    cdf = np.cumsum(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1))
    if not cdf[-1] > 0:
        raise ValueError("the mesh has zero surface area (all faces are degenerate)")
    rng = np.random.default_rng(seed)
    # side="right" never lands on a zero-area face: its cdf step is empty.
    picked = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right")
    picked = np.minimum(picked, len(cdf) - 1)  # u * total can round up to total
    s, t = np.sqrt(rng.random(n))[:, None], rng.random(n)[:, None]
    return (1 - s) * a[picked] + s * (1 - t) * b[picked] + s * t * c[picked]


def _triangle_corners(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(F, 3 corners, 3 xyz) float64, after checking indices and coordinates."""
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if len(triangles) == 0:
        raise ValueError("the mesh has no faces")
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise ValueError(f"a face refers to a vertex outside 0..{len(vertices) - 1}")
    if not np.isfinite(vertices).all():
        raise ValueError("the mesh has NaN or infinite vertex coordinates")
    return vertices[triangles]


# --------------------------------------------------------------------------------------------
# Voxel grid
# --------------------------------------------------------------------------------------------


def voxel_downsample(xyz: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point per occupied voxel of edge `voxel_size` (xyz units): the mean of its points.

    xyz: (N, 3) finite. Returns (M, 3) float32, M = occupied voxels, ordered by integer voxel
    coordinates (x, then y, then z), so the output is deterministic.
    """
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0; got {voxel_size}")
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"xyz must be (N, 3); got shape {pts.shape}")
    if len(pts) == 0:
        return np.empty((0, 3), dtype=np.float32)
    if not np.isfinite(pts).all():
        raise ValueError("xyz contains NaN or infinite values")
    inverse = _voxel_inverse(np.floor(pts / voxel_size).astype(np.int64))
    counts = np.bincount(inverse)
    sums = np.stack([np.bincount(inverse, weights=pts[:, d]) for d in range(3)], axis=1)
    return (sums / counts[:, None]).astype(np.float32)


def _voxel_inverse(keys: np.ndarray) -> np.ndarray:
    """For each row of integer voxel coords (N, 3), the rank of its voxel in sorted order."""
    keys = keys - keys.min(axis=0)
    extent = keys.max(axis=0) + 1
    if float(extent[0]) * float(extent[1]) * float(extent[2]) < 2**62:
        # One int64 per voxel, lexicographic like the rows: much faster than unique(axis=0).
        flat = (keys[:, 0] * extent[1] + keys[:, 1]) * extent[2] + keys[:, 2]
        return np.unique(flat, return_inverse=True)[1].reshape(-1)
    return np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1)
