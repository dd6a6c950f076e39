"""Operations: readiness, versions, Prometheus metrics (liveness, GET /health, is in health.py)."""

from importlib import metadata
from typing import Any, Literal

from fastapi import APIRouter, Depends, Request, Response
from pydantic import BaseModel, Field

from service import __version__
from service.api.deps import PipelineDep, require_key, require_metrics_key
from service.api.metrics import CONTENT_TYPE
from service.api.schemas import ErrorBody
from service.features.base import FeatureExtractor

router = APIRouter(tags=["operations"])
NOT_READY: dict[int | str, dict[str, Any]] = {
    503: {"model": ErrorBody, "description": "not_ready: the index is not loaded"}
}
KEYED: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorBody, "description": "unauthorized: X-API-Key needed"},
    403: {"model": ErrorBody, "description": "forbidden: a wrong X-API-Key"},
}

# Library -> the distributions that provide it, first installed one reported. Read from the
# package metadata, so nothing is imported for it (open3d alone takes seconds).
LIBRARIES = {
    "numpy": ("numpy",),
    "faiss": ("faiss-cpu", "faiss-gpu", "faiss"),
    "open3d": ("open3d-cpu", "open3d"),
    "fastapi": ("fastapi",),
    "onnxruntime": ("onnxruntime", "onnxruntime-gpu"),
}


class Ready(BaseModel):
    status: Literal["ready"] = Field(description="the index and the extractor are loaded")
    categories: dict[str, int] = Field(description="number of CAD models per category")


class ExtractorVersion(BaseModel):
    name: str = Field(description="extractor name", examples=["classical-fpfh"])
    version: str = Field(description="extractor version (an index must match it)")


class IndexCategory(BaseModel):
    models: int = Field(description="number of CAD models")
    extractor: dict[str, Any] = Field(description="the extractor that computed its features")


class Limits(BaseModel):
    max_points: int = Field(description="points per cloud; more: 413 too_many_points")
    max_body_bytes: int = Field(description="bytes per request body; more: 413 payload_too_large")
    max_batch: int = Field(description="objects per POST /register/batch; more: 422")


class Version(BaseModel):
    service: str = Field(description="corsair service version", examples=[__version__])
    extractor: ExtractorVersion = Field(
        description="the default feature extractor, of every category without its own model"
    )
    extractors: dict[str, ExtractorVersion] = Field(
        description="the feature extractor serving each indexed category"
    )
    index: dict[str, IndexCategory] = Field(description="per category")
    libraries: dict[str, str] = Field(description="installed versions; absent when not installed")
    limits: Limits = Field(
        description="the request limits (CORSAIR_LIMITS__*), so a client can refuse a request "
        "over them before sending it"
    )


@router.get("/ready", response_model=Ready, responses=NOT_READY)
def ready(pipeline: PipelineDep) -> Ready:
    """200 once the index and the feature extractor are loaded (readiness), 503 before."""
    cats = {name: len(cat) for name, cat in pipeline.index.categories.items()}
    return Ready(status="ready", categories=cats)


@router.get(
    "/version",
    response_model=Version,
    responses=NOT_READY | KEYED,
    dependencies=[Depends(require_key)],
)
def version(pipeline: PipelineDep) -> Version:
    """Service, feature extractor, index and library versions."""
    categories = pipeline.index.categories  # one snapshot
    limits = pipeline.settings.limits
    index = {
        name: IndexCategory(models=len(cat), extractor=cat.extractor)
        for name, cat in categories.items()
    }
    return Version(
        service=__version__,
        extractor=_version(pipeline.extractors.default),
        extractors={name: _version(pipeline.extractor_for(name)) for name in categories},
        index=index,
        libraries=library_versions(),
        limits=Limits(
            max_points=limits.max_points,
            max_body_bytes=limits.max_body_bytes,
            max_batch=limits.max_batch,
        ),
    )


@router.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {"content": {"text/plain": {}}, "description": "Prometheus text format"},
        **KEYED,
    },
    dependencies=[Depends(require_metrics_key)],
)
async def metrics(request: Request) -> Response:
    """Request counts and latencies by route, stage latencies, requests in flight, refusals."""
    return Response(request.app.state.metrics.render(), media_type=CONTENT_TYPE)


def _version(extractor: FeatureExtractor) -> ExtractorVersion:
    return ExtractorVersion(name=extractor.name, version=extractor.version)


def library_versions() -> dict[str, str]:
    found = {}
    for library, distributions in LIBRARIES.items():
        for dist in distributions:
            try:
                found[library] = metadata.version(dist)
                break
            except metadata.PackageNotFoundError:
                continue
    return found
