"""Request and response bodies of the HTTP API (inputs and outputs are separate classes).

Units: CAD models and queries are in the same units (the demo catalog: unit-scale objects,
bounding-box diagonal about 1). Pose convention: ``query ≈ R @ cad_point + p``.
"""

from typing import Literal

from pydantic import BaseModel, Field

Points = list[list[float]]


class RetrieveRequest(BaseModel):
    category: str = Field(examples=["chair"])
    points: Points = Field(description="query cloud, N x 3, in the CAD models' units")
    k: int | None = Field(None, ge=1, description="how many models to return (default 5)")


class RetrieveHit(BaseModel):
    cad_id: str
    distance: float = Field(description="L2 distance between global shape descriptors")


class RetrieveResponse(BaseModel):
    category: str
    results: list[RetrieveHit]
    timing_ms: dict[str, float]


class RegisterRequest(BaseModel):
    category: str = Field(examples=["chair"])
    points: Points = Field(description="query cloud, N x 3, in the CAD models' units")
    cad_id: str | None = Field(None, description="register this model; default: retrieve top-1")
    symmetry_classes: int | None = Field(
        None, ge=1, le=8, description="G of Algorithm 1 (1 = no symmetry); default per category"
    )
    seed: int | None = Field(None, ge=0, description="RANSAC seed; same request + seed, same pose")


class RegisterResponse(BaseModel):
    category: str
    cad_id: str
    status: Literal["ok", "failed"]
    reason: str = Field(description="why the registration failed; empty when ok")
    R: list[list[float]] | None = Field(description="3 x 3 rotation; null when failed")
    p: list[float] | None = Field(description="translation, query units; null when failed")
    T: list[list[float]] | None = Field(description="4 x 4 [[R, p], [0, 1]]; null when failed")
    scd: float | None = Field(description="mean query-to-posed-CAD nearest distance, query units")
    scd_before_refine: float | None
    used_symmetry: bool
    symmetry_classes: int
    retrieval_distance: float | None = Field(description="null when cad_id was given")
    n_correspondences: int
    n_inliers: int
    inlier_ratio: float
    timing_ms: dict[str, float]


class ErrorDetail(BaseModel):
    type: str = Field(description="machine-readable error kind, e.g. invalid_point_cloud")
    message: str = Field(description="what is wrong, for a person")


class ErrorBody(BaseModel):
    error: ErrorDetail


class Health(BaseModel):
    status: Literal["ok"]
    version: str
    extractor: str
    categories: dict[str, int] = Field(description="number of CAD models per category")
