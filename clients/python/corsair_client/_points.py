"""Point clouds to the wire: arrays as compact base64, lists as they are, files as uploads; and
the base64 clouds of answers back to arrays.

The base64 form is ``{"dtype": "float32", "shape": [N, 3], "data": "<base64>"}``: the raw
little-endian, C-order float32 bytes, about 4x smaller than JSON lists.
"""

from __future__ import annotations

import base64
import binascii
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# An (N, 3) numpy array, N x 3 nested lists, an Open3D PointCloud (anything with `.points`),
# or the path of a point-cloud or mesh file the server reads (.npy .ply .pcd .xyz .pts .obj ...).
PointsLike = np.ndarray | Sequence[Sequence[float]] | str | os.PathLike | Any


@dataclass(frozen=True)
class Payload:
    """Either `points` (a JSON value) or `file` (name, bytes) for a multipart upload; `count`
    is the number of points when the client knows it (not for a file the server reads)."""

    points: Any = None
    file: tuple[str, bytes] | None = None
    count: int | None = None


def encode_points(xyz: np.ndarray) -> dict:
    """The base64 wire form of xyz (N, 3), as float32."""
    arr = np.ascontiguousarray(xyz, dtype="<f4")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must be an (N, 3) array; got shape {arr.shape}")
    return {
        "dtype": "float32",
        "shape": list(arr.shape),
        "data": base64.b64encode(arr.data).decode(),
    }


def decode_wire(value: Any) -> np.ndarray:
    """xyz (N, 3) float32 from the base64 wire form (float32 or float64 on the wire), a new
    writable array; an (N, 3) array is taken as it is, so a model can be built from one.
    ValueError when the value is neither (pydantic reports it as a validation error)."""
    if isinstance(value, np.ndarray):
        return _xyz(value.astype(np.float32))
    if not isinstance(value, dict) or not {"dtype", "shape", "data"} <= set(value):
        raise ValueError("points must be {dtype, shape, data} (the base64 form) or an array")
    if value["dtype"] not in ("float32", "float64"):
        raise ValueError(f"points dtype must be float32 or float64; got {value['dtype']!r}")
    try:
        raw = base64.b64decode(value["data"], validate=True)
        flat = np.frombuffer(raw, dtype="<f4" if value["dtype"] == "float32" else "<f8")
        shape = tuple(int(n) for n in value["shape"])
    except (binascii.Error, TypeError) as exc:
        raise ValueError(f"points data does not decode: {exc}") from None
    if flat.size != np.prod(shape):
        need = int(np.prod(shape))
        raise ValueError(f"points data holds {flat.size} numbers; shape {list(shape)} needs {need}")
    return _xyz(flat.reshape(shape).astype(np.float32))


def _xyz(arr: np.ndarray) -> np.ndarray:
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must be an (N, 3) array; got shape {arr.shape}")
    return arr


def to_payload(points: PointsLike) -> Payload:
    if isinstance(points, (str, os.PathLike)):
        path = Path(points)
        return Payload(file=(path.name, path.read_bytes()))  # bytes, so a retry can resend them
    if isinstance(points, np.ndarray):
        return Payload(points=encode_points(points), count=len(points))
    if hasattr(points, "points"):  # an Open3D PointCloud, duck-typed: Open3D is never imported
        xyz = np.asarray(points.points)
        return Payload(points=encode_points(xyz), count=len(xyz))
    if isinstance(points, Sequence):
        rows = [list(row) for row in points]  # the server checks the rows
        return Payload(points=rows, count=len(rows))
    raise TypeError(
        "points must be an (N, 3) numpy array, nested lists, an Open3D point cloud or a file "
        f"path; got {type(points).__name__}"
    )


def to_json_payload(points: PointsLike) -> Payload:
    """The JSON form only, for bodies that cannot carry a file (POST /register/batch)."""
    if isinstance(points, (str, os.PathLike)):
        raise ValueError("register_batch takes arrays, lists or point clouds, not file paths")
    return to_payload(points)
