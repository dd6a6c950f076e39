from fastapi import APIRouter

from service.api.deps import PipelineDep
from service.api.schemas import ErrorBody, RetrieveHit, RetrieveRequest, RetrieveResponse

router = APIRouter(tags=["retrieval"])
ERRORS = {code: {"model": ErrorBody} for code in (404, 413, 422)}


@router.post("/retrieve", response_model=RetrieveResponse, responses=ERRORS)
def retrieve(body: RetrieveRequest, pipeline: PipelineDep) -> RetrieveResponse:
    """The k CAD models of `category` most similar to the query, nearest first."""
    out = pipeline.retrieve(body.points, body.category, body.k)
    hits = [RetrieveHit(cad_id=h.cad_id, distance=h.distance) for h in out.hits]
    return RetrieveResponse(category=out.category, results=hits, timing_ms=out.timing_ms)
