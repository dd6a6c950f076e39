"""The one check of a point cloud: `as_points` turns array-like data into xyz (N, 3) float32.

Every cloud that enters the service goes through `as_points` once: a request's points (in
Pipeline.encode or CadLibrary.add), a file's (in readers.read_point_cloud). A cloud already
checked travels as `ValidatedPoints`, which a later `as_points` takes back checking only the
point count against its own limits.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.errors import InvalidPointCloud, TooManyPoints

# Beyond this a coordinate is almost surely a unit mix-up (mm read as km) or garbage, and float32
# would keep too few significant digits for registration at millimetre scale.
MAX_ABS_COORDINATE = 1e6


@dataclass(frozen=True, eq=False)
class ValidatedPoints:
    """A cloud `as_points` has already validated, handed on to the `as_points` of the code that
    uses it (an upload read by readers.read_point_cloud_bytes, on its way to the pipeline or
    the library). That `as_points` checks only the count against its own limits and returns
    `xyz` itself: wrap nothing but an `as_points` result."""

    xyz: np.ndarray  # (N, 3) float32, C-contiguous; made read-only, so it stays valid

    def __post_init__(self) -> None:
        xyz = self.xyz
        if not (
            isinstance(xyz, np.ndarray)
            and xyz.dtype == np.float32
            and xyz.ndim == 2
            and xyz.shape[1] == 3
            and xyz.flags.c_contiguous
        ):
            raise TypeError("ValidatedPoints holds an (N, 3) float32 array from as_points")
        xyz.flags.writeable = False

    def __len__(self) -> int:
        return len(self.xyz)


def as_points(
    data: Any, *, min_points: int = 16, max_points: int | None = None, name: str = "points"
) -> np.ndarray:
    """Validate array-like `data` into a new xyz (N, 3) float32 C-contiguous array.

    `name` starts every error message. Raises InvalidPointCloud (shape, dtype, NaN/inf,
    implausible magnitude, fewer than `min_points`) or TooManyPoints (more than `max_points`).
    `ValidatedPoints` are only counted, and their read-only array is returned, not a copy.
    """
    if isinstance(data, ValidatedPoints):
        _check_count(len(data.xyz), min_points, max_points, name)
        return data.xyz
    arr = _as_numeric_array(data, name)
    if arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, 3)  # `[]` is an empty cloud, not a shape error
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidPointCloud(
            f"{name} must be an (N, 3) array of numbers; got shape {tuple(arr.shape)}"
        )
    _check_count(len(arr), min_points, max_points, name)
    # Floats are checked as they are; ints in float64, where huge values compare exactly and
    # abs() cannot overflow.
    values = arr if arr.dtype.kind == "f" else arr.astype(np.float64)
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
    if not np.isfinite(values).all():
        row = int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])
        raise InvalidPointCloud(f"{name} contain NaN or infinite values (first at row {row})")
    largest = float(max(values.max(), -values.min())) if values.size else 0.0
    if largest > MAX_ABS_COORDINATE:
        raise InvalidPointCloud(
            f"{name}: coordinates up to {largest:.3g} are implausible "
            f"(limit 1e6 in the caller's units)"
        )
