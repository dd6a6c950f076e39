from fastapi import APIRouter, Depends, Request
from starlette.concurrency import run_in_threadpool

from service.api.body import openapi_body, parse_body
from service.api.context import annotate
from service.api.deps import PipelineDep, require_key
from service.api.metrics import observe_stages
from service.api.points import decode_points
from service.api.schemas import (
    POINT_ROUTE_ERRORS,
    RetrieveHit,
    RetrieveRequest,
    RetrieveResponse,
    choice_of,
)

router = APIRouter(tags=["retrieval"], dependencies=[Depends(require_key)])


@router.post(
    "/retrieve",
    response_model=RetrieveResponse,
    responses=POINT_ROUTE_ERRORS,
    openapi_extra=openapi_body(RetrieveRequest),
)
async def retrieve(request: Request, pipeline: PipelineDep) -> RetrieveResponse:
    """The k CAD models of `category` (every category, when omitted) most similar to the query,
    nearest first.

    Body: JSON (points as lists or base64) or multipart with the cloud as the `file` part.
    """
    limits = pipeline.settings.limits
    body = await parse_body(request, RetrieveRequest, limits)
    points = decode_points(body.points, limits.max_points)
    out = await run_in_threadpool(
        pipeline.retrieve, points, body.category, body.k, body.candidates, body.up,
        body.scale, body.scale_range,
    )  # fmt: skip
    annotate(points=len(points), timing_ms=out.timing_ms, outcome="ok")
    observe_stages("/retrieve", out.timing_ms)
    return RetrieveResponse(
        category=out.category,
        category_choice=choice_of(out.category_choice),
        results=[
            RetrieveHit(cad_id=h.cad_id, distance=h.distance, chamfer=h.chamfer, scale=h.scale)
            for h in out.hits
        ],
        warnings=list(out.warnings),
        timing_ms=out.timing_ms,
    )
