"""Typed answers, mirroring the service's response bodies by name and field (see /docs).

tests/clients/test_contract.py checks these against the live OpenAPI schema. Unknown fields
are ignored, so a newer server with more fields still parses. Pose convention:
``query ≈ s * R @ cad_point + p``, with R a pure rotation and s the CAD model's size in the
query (exactly 1 unless the request asked for ``scale="estimate"``), so ``T = [[s R, p], [0, 1]]``;
R (3, 3), p (3,), T (4, 4) are float64 numpy arrays. Clouds the server hands back (`points`) are
xyz (N, 3) float32 numpy arrays, base64 on the wire.
"""

from __future__ import annotations

from enum import Enum
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, PlainSerializer, PlainValidator, WithJsonSchema

from corsair_client._points import decode_wire, encode_points


def _array(value: Any) -> np.ndarray:
    return np.asarray(value, dtype=np.float64)


def _array_schema(ndim: int) -> dict:
    schema: dict = {"type": "number"}
    for _ in range(ndim):
        schema = {"type": "array", "items": schema}
    return schema


# A JSON nested list on the wire, a numpy array in Python (and a list again in model_dump).
Vector = Annotated[
    np.ndarray,
    PlainValidator(_array),
    PlainSerializer(np.ndarray.tolist),
    WithJsonSchema(_array_schema(1)),
]
Matrix = Annotated[
    np.ndarray,
    PlainValidator(_array),
    PlainSerializer(np.ndarray.tolist),
    WithJsonSchema(_array_schema(2)),
]

# The base64 wire form on the wire (and again in model_dump), an (N, 3) float32 array in Python.
Cloud = Annotated[
    np.ndarray,
    PlainValidator(decode_wire),
    PlainSerializer(encode_points),
    WithJsonSchema(
        {
            "type": "object",
            "properties": {
                "dtype": {"type": "string", "enum": ["float32", "float64"]},
                "shape": {"type": "array", "items": {"type": "integer"}},
                "data": {"type": "string"},
            },
            "required": ["dtype", "shape", "data"],
        }
    ),
]


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True)


class RegistrationStatus(str, Enum):
    OK = "ok"
    LOW_CONFIDENCE = "low_confidence"  # a pose, but a poor fit (high SCD or few inliers)
    FAILED = "failed"  # no pose: R, p and T are None


class RetrieveHit(_Model):
    cad_id: str
    distance: float  # L2 distance between global shape descriptors
    chamfer: float | None = None  # aligned Chamfer distance of the re-ranking; None when off
    # With scale="estimate": the model's size s in the query; None with scale fixed, and from
    # servers before the scale option.
    scale: float | None = None


class CategoryChoice(_Model):
    """How the server chose the category of a request that named none."""

    chamfer: float  # mean aligned Chamfer distance of the category's 3 best models, query units
    runner_up: str | None  # the next-best category
    runner_up_chamfer: float | None


class RetrieveResponse(_Model):
    category: str
    category_choice: CategoryChoice | None = None  # None: the request named the category
    results: list[RetrieveHit]  # best first
    warnings: list[str]
    timing_ms: dict[str, float]


class Alternative(_Model):
    cad_id: str
    retrieval_distance: float | None
    status: RegistrationStatus  # ok or failed
    scd: float | None
    # Its pose; None when failed, and from servers before alternatives carried one.
    R: Matrix | None = None  # (3, 3) rotation
    p: Vector | None = None  # (3,), query units
    T: Matrix | None = None  # (4, 4) [[s R, p], [0, 1]]
    # Its size: query ≈ s * R @ cad + p. The server always sends a number (failed ones too);
    # 1 with scale fixed and from servers before the scale option.
    s: float = 1.0


class OtherPose(_Model):
    R: Matrix  # (3, 3) rotation
    p: Vector  # (3,), query units
    T: Matrix  # (4, 4) [[s R, p], [0, 1]]
    s: float = 1.0  # query ≈ s * R @ cad + p; 1 with scale fixed and from older servers
    scd: float  # not ICP-polished


class RegisterResponse(_Model):
    category: str
    category_choice: CategoryChoice | None = None  # None: the request named the category
    cad_id: str
    status: RegistrationStatus
    reason: str  # why the status is not ok; empty when ok
    R: Matrix | None  # (3, 3) rotation of the CAD model into the query frame, never scaled
    p: Vector | None  # (3,) translation, query units
    T: Matrix | None  # (4, 4) [[s R, p], [0, 1]]: query ≈ T @ [cad, 1]
    # The CAD model's size in the query, query ≈ s * R @ cad + p: exactly 1 with scale fixed
    # (the default), and from servers before the scale option.
    s: float = 1.0
    scd: float | None  # mean distance from each query point to the posed CAD model, query units
    scd_before_refine: float | None
    refined: bool
    used_symmetry: bool
    symmetry_classes: int
    retrieval_distance: float | None
    retrieval_margin: float | None
    n_correspondences: int
    n_inliers: int
    inlier_ratio: float
    alternatives: list[Alternative]
    # The model's next-best distinct poses by SCD (empty from servers before them).
    other_poses: list[OtherPose] = []
    warnings: list[str]
    timing_ms: dict[str, float]

    @property
    def found(self) -> bool:
        """Whether a pose was found (status ok or low_confidence)."""
        return self.status is not RegistrationStatus.FAILED


class RegisterBatchResponse(_Model):
    results: list[RegisterResponse]  # in the order of the objects
    timing_ms: dict[str, float]


class ModelInfo(_Model):
    cad_id: str
    category: str
    source: str
    n_points: int  # stored points, after voxel downsampling
    symmetry_classes: int | None  # the model's own G; None: its category's
    # Grows with every write of the model, never reused; None from servers before versions.
    version: int | None = None

    @property
    def etag(self) -> str | None:
        """The model's ETag, what if_match= takes: '"<category>/<cad_id>/<version>"'."""
        return None if self.version is None else f'"{self.category}/{self.cad_id}/{self.version}"'


class ModelList(_Model):
    total: int  # models matching the filter, over all pages
    offset: int
    limit: int
    models: list[ModelInfo]  # ordered by category, then cad_id


class ModelWritten(ModelInfo):
    result: Literal["created", "replaced"]
    category_created: bool


class ModelPoints(_Model):
    cad_id: str
    category: str
    n_points: int  # stored for the model; `points` holds every k-th, at most max_points
    points: Cloud  # (n, 3) float32, the model's own frame, query units: pose by R, p


class DemoScan(_Model):
    """A catalog model as a sensor would see it, under a random pose, with that pose: the truth
    a registration should recover (``scan ≈ s * R @ cad_point + p``; s = 1 unless the scan was
    asked for resized)."""

    category: str
    cad_id: str
    partial: bool  # only the side visible from a random viewpoint
    seed: int  # one seed, one scan
    points: Cloud  # (N, 3) float32, query units
    s: float = 1.0  # the true size; 1 from servers before the scale option
    R: Matrix  # (3, 3) rotation
    p: Vector  # (3,)
    T: Matrix  # (4, 4) [[s R, p], [0, 1]]


class DecodedPoints(_Model):
    n_points: int
    source: str  # the uploaded file's name, or "json"
    points: Cloud  # (N, 3) float32, exactly the cloud /register reads from that input


class Health(_Model):
    status: str
    version: str
    extractor: str  # the default one, of categories without a model of their own
    extractors: dict[str, str] = {}  # the one serving each indexed category
    categories: dict[str, int]  # CAD models per category


class Ready(_Model):
    status: str
    categories: dict[str, int]


class ExtractorVersion(_Model):
    name: str
    version: str


class IndexCategory(_Model):
    models: int
    extractor: dict[str, Any]


class Limits(_Model):
    """The server's request limits (CORSAIR_LIMITS__*); the client refuses a request over them
    before sending it (RequestTooLargeError)."""

    max_points: int  # points per cloud
    max_body_bytes: int  # bytes per request body
    max_batch: int  # objects per register_batch


class Version(_Model):
    service: str
    extractor: ExtractorVersion  # the default one
    extractors: dict[str, ExtractorVersion] = {}  # the one serving each indexed category
    index: dict[str, IndexCategory]
    libraries: dict[str, str]
    limits: Limits | None = None  # None from servers before they published them


class ErrorDetail(_Model):
    type: str
    message: str
    request_id: str


class ErrorBody(_Model):
    error: ErrorDetail
