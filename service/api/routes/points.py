"""Clouds handed back: a file decoded as the service reads it, and demo scans of the catalog.

The viewer decodes a dropped file here once and then sends the decoded cloud to /register, so
what it shows is what was registered; GET /demo/scan gives it (and anyone) a query with a
known true pose.
"""

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request
from fastapi.concurrency import run_in_threadpool

from service.api.body import FILE_FIELD, openapi_body, parse_body
from service.api.deps import PipelineDep, require_key
from service.api.point_schemas import DecodedPoints, DecodeRequest, DemoScan
from service.api.points import EncodedPoints, decode_points, encode_points
from service.api.schemas import POINT_ROUTE_ERRORS, ErrorBody
from service.geometry.rigid import to_matrix
from service.pointcloud.validation import as_points
from service.scans import demo_scan

router = APIRouter(tags=["points"], dependencies=[Depends(require_key)])


@router.post(
    "/points/decode",
    response_model=DecodedPoints,
    responses=POINT_ROUTE_ERRORS,
    openapi_extra=openapi_body(DecodeRequest),
)
async def decode(request: Request, pipeline: PipelineDep) -> DecodedPoints:
    """The cloud of a file (multipart, part `file`) or a JSON body, read and validated exactly
    as /register reads it; a 422 or 413 here is the one /register would answer."""
    limits = pipeline.settings.limits
    body = await parse_body(request, DecodeRequest, limits)
    points = decode_points(body.points, limits.max_points)
    xyz = as_points(points, min_points=limits.min_points, max_points=limits.max_points)
    source = "json"
    if request.headers.get("content-type", "").startswith("multipart/form-data"):
        upload = (await request.form()).get(FILE_FIELD)  # parsed once: Starlette keeps it
        source = getattr(upload, "filename", None) or "upload"
    return DecodedPoints(
        n_points=len(xyz), source=source, points=EncodedPoints(**encode_points(xyz))
    )


@router.get(
    "/demo/scan",
    response_model=DemoScan,
    responses={code: {"model": ErrorBody} for code in (401, 403, 404, 409, 422)},
)
async def scan(
    pipeline: PipelineDep,
    category: Annotated[str | None, Query(description="default: one drawn from the seed")] = None,
    cad_id: Annotated[str | None, Query(description="default: one drawn from the seed")] = None,
    partial: Annotated[bool, Query(description="only the side seen from a viewpoint")] = False,
    seed: Annotated[int, Query(ge=0, description="one seed, one scan")] = 0,
    n_points: Annotated[int, Query(ge=1, le=100_000, description="at most this many")] = 5000,
    scale: Annotated[
        float, Query(ge=0.1, le=10, description='resize the scan: try "scale": "estimate"')
    ] = 1.0,
) -> DemoScan:
    """A catalog model as a sensor would see it, under a random pose, with that pose (the
    truth a registration should recover: scan ≈ s * R @ cad + p, s = `scale`)."""
    out = await run_in_threadpool(
        demo_scan, pipeline.index, category=category, cad_id=cad_id, partial=partial,
        seed=seed, n_points=n_points, scale=scale,
    )  # fmt: skip
    return DemoScan(
        category=out.category,
        cad_id=out.cad_id,
        partial=out.partial,
        seed=out.seed,
        points=EncodedPoints(**encode_points(out.xyz)),
        s=out.scale,
        R=out.rotation.tolist(),
        p=out.translation.tolist(),
        T=to_matrix(out.scale * out.rotation, out.translation).tolist(),
    )
