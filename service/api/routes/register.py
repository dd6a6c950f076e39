import math
import time

from fastapi import APIRouter, Depends, Request
from starlette.concurrency import run_in_threadpool

from service.api.body import openapi_body, parse_body, parse_json_body
from service.api.context import annotate
from service.api.deps import PipelineDep, require_key
from service.api.metrics import observe_stages
from service.api.points import decode_points
from service.api.schemas import (
    POINT_ROUTE_ERRORS,
    Alternative,
    OtherPose,
    RegisterBatchRequest,
    RegisterBatchResponse,
    RegisterRequest,
    RegisterResponse,
    choice_of,
)
from service.errors import CorsairError, InvalidRequest
from service.geometry.rigid import to_matrix
from service.pipeline import Pipeline, Registration

router = APIRouter(tags=["registration"], dependencies=[Depends(require_key)])


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _pose(found: bool, rotation, translation, s: float = 1.0) -> dict:
    """R, p, T and s of a pose (T = [[s R, p], [0, 1]]), or nulls: a failed registration
    carries no pose, never an identity."""
    if not found:
        return {"R": None, "p": None, "T": None, "s": s}
    T = to_matrix(rotation if s == 1.0 else s * rotation, translation)
    return {"R": rotation.tolist(), "p": translation.tolist(), "T": T.tolist(), "s": s}


def to_response(out: Registration) -> RegisterResponse:
    r = out.best.result
    pose = r.found
    others = [
        Alternative(
            cad_id=a.cad_id,
            retrieval_distance=a.retrieval_distance,
            status="ok" if a.result.found else "failed",
            scd=_finite(a.result.scd),
            **_pose(a.result.found, a.result.rotation, a.result.translation, a.result.scale),
        )
        for a in out.others
    ]
    return RegisterResponse(
        category=out.category,
        category_choice=choice_of(out.category_choice),
        cad_id=out.best.cad_id,
        status=out.status,  # type: ignore[arg-type]
        reason=out.reason,
        **_pose(pose, r.rotation, r.translation, r.scale),
        scd=_finite(r.scd),
        scd_before_refine=_finite(r.scd_before_refine),
        refined=r.refined,
        used_symmetry=r.used_symmetry,
        symmetry_classes=r.symmetry_classes,
        retrieval_distance=out.best.retrieval_distance,
        retrieval_margin=out.retrieval_margin,
        n_correspondences=r.n_correspondences,
        n_inliers=r.n_inliers,
        inlier_ratio=r.inlier_ratio,
        alternatives=others,
        other_poses=[
            OtherPose(**_pose(True, h.rotation, h.translation, h.scale), scd=h.scd)
            for h in (r.other_poses if pose else ())
        ],
        warnings=list(out.warnings),
        timing_ms=out.timing_ms,
    )


def _run(pipeline: Pipeline, body: RegisterRequest, route: str = "/register") -> RegisterResponse:
    points = decode_points(body.points, pipeline.settings.limits.max_points)
    out = pipeline.register(
        points,
        body.category,
        body.cad_id,
        top_k=body.top_k,
        candidates=body.candidates,
        symmetry_classes=body.symmetry_classes,
        seed=body.seed,
        refine=body.refine,
        up=body.up,
        time_budget_ms=body.time_budget_ms,
        scale=body.scale,
        scale_range=body.scale_range,
    )
    annotate(points=len(points), timing_ms=out.timing_ms, outcome=out.status)
    observe_stages(route, out.timing_ms)
    return to_response(out)


@router.post(
    "/register",
    response_model=RegisterResponse,
    responses=POINT_ROUTE_ERRORS,
    openapi_extra=openapi_body(RegisterRequest),
)
async def register(request: Request, pipeline: PipelineDep) -> RegisterResponse:
    """Retrieve (unless cad_id is given) and register: the CAD model's pose in the query frame.

    Body: JSON (points as lists or base64) or multipart with the cloud as the `file` part.
    A registration that finds no pose is still a 200, with status `failed` and a reason.
    """
    body = await parse_body(request, RegisterRequest, pipeline.settings.limits)
    return await run_in_threadpool(_run, pipeline, body)


def _run_batch(pipeline: Pipeline, body: RegisterBatchRequest) -> RegisterBatchResponse:
    start, results = time.perf_counter(), []
    for i, obj in enumerate(body.objects):
        try:
            results.append(_run(pipeline, obj, "/register/batch"))
        except CorsairError as exc:
            raise type(exc)(f"objects[{i}]: {exc}") from None
    total = round(1000 * (time.perf_counter() - start), 3)
    return RegisterBatchResponse(results=results, timing_ms={"total": total})


@router.post(
    "/register/batch",
    response_model=RegisterBatchResponse,
    responses=POINT_ROUTE_ERRORS,
    openapi_extra=openapi_body(RegisterBatchRequest, upload=False),
)
async def register_batch(request: Request, pipeline: PipelineDep) -> RegisterBatchResponse:
    """Register several objects of one frame; each object is a /register body.

    One invalid object fails the whole batch with a 4xx that names it (objects[i])."""
    # Parsed here, not by FastAPI: after the key, with the nesting bound of every JSON body.
    body = await parse_json_body(request, RegisterBatchRequest)
    limit = pipeline.settings.limits.max_batch
    if len(body.objects) > limit:
        raise InvalidRequest(f"a batch holds at most {limit} objects; got {len(body.objects)}")
    return await run_in_threadpool(_run_batch, pipeline, body)
