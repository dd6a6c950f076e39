import math

from fastapi import APIRouter

from service.api.deps import PipelineDep
from service.api.schemas import ErrorBody, RegisterRequest, RegisterResponse
from service.pipeline import Registration
from service.registration.geometry import to_matrix

router = APIRouter(tags=["registration"])
ERRORS = {code: {"model": ErrorBody} for code in (404, 413, 422)}


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def to_response(out: Registration) -> RegisterResponse:
    r = out.result
    pose = r.found  # a failed registration carries no pose at all, never an identity
    return RegisterResponse(
        category=out.category,
        cad_id=out.cad_id,
        status="ok" if r.found else "failed",
        reason=r.reason,
        R=r.rotation.tolist() if pose else None,
        p=r.translation.tolist() if pose else None,
        T=to_matrix(r.rotation, r.translation).tolist() if pose else None,
        scd=_finite(r.scd),
        scd_before_refine=_finite(r.scd_before_refine),
        used_symmetry=r.used_symmetry,
        symmetry_classes=r.symmetry_classes,
        retrieval_distance=out.retrieval_distance,
        n_correspondences=r.n_correspondences,
        n_inliers=r.n_inliers,
        inlier_ratio=r.inlier_ratio,
        timing_ms=out.timing_ms,
    )


@router.post("/register", response_model=RegisterResponse, responses=ERRORS)
def register(body: RegisterRequest, pipeline: PipelineDep) -> RegisterResponse:
    """Retrieve (unless cad_id is given) and register: the CAD model's pose in the query frame."""
    out = pipeline.register(
        body.points, body.category, body.cad_id, body.symmetry_classes, body.seed
    )
    return to_response(out)
