"""Point clouds on the wire: nested JSON lists, a compact base64 array, or an uploaded file.

The base64 form is ``{"dtype": "float32", "shape": [N, 3], "data": "<base64>"}``: the raw
little-endian, C-order bytes of the array (numpy: ``base64.b64encode(a.astype("<f4").tobytes())``).
It is about 4x smaller than JSON lists and parses with no per-number work.

`decode_points` is the API layer's one decoding of a request's points; their validation is
as_points' (Pipeline.encode, CadLibrary.add), once.
"""

import base64
import binascii
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field, StrictFloat

from service.errors import InvalidPointCloud, TooManyPoints
from service.pointcloud.validation import ValidatedPoints

_DTYPES = {"float32": "<f4", "float64": "<f8"}


class EncodedPoints(BaseModel):
    dtype: Literal["float32", "float64"] = Field(description="element type, little-endian")
    shape: tuple[int, int] = Field(description="[N, 3]", examples=[[5000, 3]])
    data: str = Field(description="base64 of the N*3 elements, C order")


# Strict: a JSON string is not a coordinate ("0.5" is refused, not coerced); ints are numbers.
Points = list[list[StrictFloat]] | EncodedPoints
POINTS_DESCRIPTION = (
    "query cloud in the CAD models' units: N x 3 nested lists, or the compact "
    '{"dtype": "float32", "shape": [N, 3], "data": "<base64>"} form'
)


def decode_points(
    points: Points | ValidatedPoints, max_points: int | None = None
) -> np.ndarray | list | ValidatedPoints:
    """The points of a request body, as as_points takes them: the base64 form decoded to an
    array (a read-only view of its bytes, checked only as far as decoding needs: the shape it
    claims, the count against `max_points` before decoding, the base64, the byte length).
    Lists, which pydantic has parsed, and an upload's cloud, read and validated from its file
    (parse_body), are returned as they are."""
    if not isinstance(points, EncodedPoints):
        return points
    n, cols = points.shape
    if n < 0 or cols != 3:
        raise InvalidPointCloud(f"points shape must be [N, 3]; got {list(points.shape)}")
    if max_points is not None and n > max_points:
        raise TooManyPoints(f"points has {n} points; the limit is {max_points}")
    try:
        raw = base64.b64decode(points.data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise InvalidPointCloud(f"points data is not valid base64: {exc}") from None
    itemsize = np.dtype(_DTYPES[points.dtype]).itemsize
    if len(raw) != n * cols * itemsize:
        raise InvalidPointCloud(
            f"points data holds {len(raw)} bytes; shape {[n, cols]} of {points.dtype} needs "
            f"{n * cols * itemsize}"
        )
    return np.frombuffer(raw, dtype=_DTYPES[points.dtype]).reshape(n, cols)


def encode_points(xyz: np.ndarray, dtype: str = "float32") -> dict:
    """The base64 wire form of xyz (N, 3), as a JSON-ready dict: what a caller sends (tests,
    benchmarks), and the clouds the service hands back (routes/points.py, GET
    /models/{cad_id}/points); a request's own cloud is never re-encoded."""
    arr = np.ascontiguousarray(xyz, dtype=_DTYPES[dtype])
    return {
        "dtype": dtype,
        "shape": list(arr.shape),
        "data": base64.b64encode(arr.tobytes()).decode(),
    }
