"""The CAD library: list, read, upload and delete models (service/library.py does the work)."""

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool

from index.store import CadModel
from service.api.body import openapi_body, parse_body
from service.api.deps import LibraryDep, require_read_key, require_write_key
from service.api.model_schemas import ModelInfo, ModelList, ModelUpload, ModelWritten
from service.api.point_schemas import ModelPoints
from service.api.points import EncodedPoints, decode_points, encode_points
from service.api.schemas import ErrorBody

router = APIRouter(tags=["models"])
READ = [Depends(require_read_key)]
WRITE = [Depends(require_write_key)]
CategoryQuery = Annotated[
    str | None, Query(description="the model's category; needed when the cad_id is in several")
]


def _errors(*codes: int) -> dict:
    return {code: {"model": ErrorBody} for code in codes}


def _info(m: CadModel) -> ModelInfo:
    return ModelInfo(
        cad_id=m.cad_id,
        category=m.category,
        source=m.source,
        n_points=len(m.xyz),
        symmetry_classes=m.symmetry_classes,
    )


@router.get(
    "/models", response_model=ModelList, dependencies=READ, responses=_errors(401, 403, 404)
)
def list_models(
    library: LibraryDep,
    category: Annotated[str | None, Query(description="only this category")] = None,
    offset: Annotated[int, Query(ge=0)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> ModelList:
    """One page of the CAD library, ordered by category, then cad_id."""
    models = library.models(category)
    page = [_info(m) for m in models[offset : offset + limit]]
    return ModelList(total=len(models), offset=offset, limit=limit, models=page)


@router.get(
    "/models/{cad_id}",
    response_model=ModelInfo,
    dependencies=READ,
    responses=_errors(401, 403, 404, 409),
)
def get_model(cad_id: str, library: LibraryDep, category: CategoryQuery = None) -> ModelInfo:
    """One model; 409 when the cad_id is in several categories and no category is given."""
    return _info(library.get(cad_id, category))


@router.get(
    "/models/{cad_id}/points",
    response_model=ModelPoints,
    dependencies=READ,
    responses=_errors(401, 403, 404, 409),
)
def get_model_points(
    cad_id: str,
    library: LibraryDep,
    category: CategoryQuery = None,
    max_points: Annotated[int, Query(ge=1, le=100_000, description="at most this many")] = 2048,
) -> ModelPoints:
    """A model's stored points (every k-th, to at most max_points), in its own frame and query
    units: pose them by a registration's R, p to draw the model over the query."""
    model, xyz = library.points(cad_id, category)
    step = -(-len(xyz) // max_points)  # ceil: the fewest points dropped
    return ModelPoints(
        cad_id=model.cad_id,
        category=model.category,
        n_points=len(xyz),
        points=EncodedPoints(**encode_points(xyz[::step])),
    )


@router.post(
    "/models",
    status_code=201,
    response_model=ModelWritten,
    dependencies=WRITE,
    responses={200: {"model": ModelWritten, "description": "replaced"}}
    | _errors(401, 403, 413, 422),
    openapi_extra=openapi_body(ModelUpload),
)
async def add_model(request: Request, response: Response, library: LibraryDep) -> ModelWritten:
    """Add a model (201), or replace the model of that cad_id (200): JSON, or a multipart upload
    with the mesh or point cloud as the part `file` and the other fields as form fields."""
    limits = library.pipeline.settings.limits
    body = await parse_body(request, ModelUpload, limits)
    points = decode_points(body.points, limits.max_points)
    out = await run_in_threadpool(
        library.add, body.cad_id, body.category, points, body.symmetry_classes, body.source
    )
    response.status_code = 201 if out.created else 200
    return ModelWritten(
        **_info(out.model).model_dump(),
        result="created" if out.created else "replaced",
        category_created=out.category_created,
    )


@router.delete(
    "/models/{cad_id}", status_code=204, dependencies=WRITE, responses=_errors(401, 403, 404, 409)
)
def delete_model(cad_id: str, library: LibraryDep, category: CategoryQuery = None) -> Response:
    """Remove a model; removing the last model of a category removes the category."""
    library.delete(cad_id, category)
    return Response(status_code=204)
