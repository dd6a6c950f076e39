"""Operations: readiness, versions, Prometheus metrics (liveness, GET /health, is in health.py)."""

from importlib import metadata
from typing import Any, Literal

from fastapi import APIRouter, Request, Response
from pydantic import BaseModel, Field

from service import __version__
from service.api.deps import PipelineDep
from service.api.metrics import CONTENT_TYPE
from service.api.schemas import ErrorBody
from service.features.base import FeatureExtractor

router = APIRouter(tags=["operations"])
NOT_READY: dict[int | str, dict[str, Any]] = {
    503: {"model": ErrorBody, "description": "not_ready: the index is not loaded"}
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


@router.get("/ready", response_model=Ready, responses=NOT_READY)
def ready(pipeline: PipelineDep) -> Ready:
    """200 once the index and the feature extractor are loaded (readiness), 503 before."""
    cats = {name: len(cat) for name, cat in pipeline.index.categories.items()}
    return Ready(status="ready", categories=cats)


@router.get("/version", response_model=Version, responses=NOT_READY)
def version(pipeline: PipelineDep) -> Version:
    """Service, feature extractor, index and library versions."""
    categories = pipeline.index.categories  # one snapshot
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
    )


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text format"}},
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
