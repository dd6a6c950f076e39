"""The CAD library: list, read, upload and delete models (service/library.py does the work).

Writes are conditional and idempotent on request: If-Match on POST and DELETE (412 when it does
not name the model's current ETag, service/versions.py), Idempotency-Key on POST (a replay gets
the first answer, byte for byte, and writes nothing; service/api/idempotency.py).
"""

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, Query, Request, Response
from fastapi.concurrency import run_in_threadpool

from index.idempotency import Answer
from index.store import CadModel
from service.api.body import openapi_body, parse_body
from service.api.deps import LibraryDep, require_read_key, require_write_key
from service.api.idempotency import KEY_RULE, REPLAYED_HEADER, check_key, request_hash
from service.api.model_schemas import ModelInfo, ModelList, ModelUpload, ModelWritten
from service.api.point_schemas import ModelPoints
from service.api.points import EncodedPoints, decode_points, encode_points
from service.api.schemas import ErrorBody
from service.versions import etag, parse_if_match

router = APIRouter(tags=["models"])
READ = [Depends(require_read_key)]
WRITE = [Depends(require_write_key)]
CategoryQuery = Annotated[
    str | None, Query(description="the model's category; needed when the cad_id is in several")
]


IfMatchHeader = Annotated[
    str | None,
    Header(
        alias="If-Match",
        description='write only if the model is at this ETag ("<category>/<cad_id>/<version>"; '
        "a list of them: any one) or, with *, exists; else 412 precondition_failed",
    ),
]
KeyHeader = Annotated[
    str | None,
    Header(
        alias="Idempotency-Key",
        description=f"{KEY_RULE}: a repeat with the same key and body gets the first answer "
        "and writes nothing (for 24 h by default); with another body, 422 "
        "idempotency_key_reused",
    ),
]


def _header(description: str) -> dict:
    return {"description": description, "schema": {"type": "string"}}


ETAG = {"ETag": _header('the model\'s "<category>/<cad_id>/<version>"')}
REPLAYED = {REPLAYED_HEADER: _header("true: the answer remembered for this Idempotency-Key")}


def _errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {code: {"model": ErrorBody} for code in codes}


def _written() -> dict[int | str, dict[str, Any]]:
    return {
        201: {"description": "created", "headers": ETAG | REPLAYED},
        200: {"model": ModelWritten, "description": "replaced", "headers": ETAG | REPLAYED},
    }


def _info(m: CadModel) -> ModelInfo:
    return ModelInfo(
        cad_id=m.cad_id,
        category=m.category,
        source=m.source,
        n_points=m.n_points,  # from the record: listing reads no arrays
        symmetry_classes=m.symmetry_classes,
        version=m.version,
    )


def _etag(m: CadModel) -> str:
    return etag(m.category, m.cad_id, m.version)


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
    total, models = library.models(category, offset, limit)
    return ModelList(total=total, offset=offset, limit=limit, models=[_info(m) for m in models])


@router.get(
    "/models/{cad_id}",
    response_model=ModelInfo,
    dependencies=READ,
    responses={200: {"headers": ETAG}} | _errors(401, 403, 404, 409),
)
def get_model(
    cad_id: str, response: Response, library: LibraryDep, category: CategoryQuery = None
) -> ModelInfo:
    """One model, with its ETag; 409 when the cad_id is in several categories and no category
    is given."""
    model = library.get(cad_id, category)
    response.headers["ETag"] = _etag(model)
    return _info(model)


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
    responses=_written() | _errors(401, 403, 412, 413, 422),
    openapi_extra=openapi_body(ModelUpload),
)
async def add_model(
    request: Request,
    library: LibraryDep,
    if_match: IfMatchHeader = None,
    idempotency_key: KeyHeader = None,
) -> Response:
    """Add a model (201), or replace the model of that cad_id (200): JSON, or a multipart upload
    with the mesh or point cloud as the part `file` and the other fields as form fields. The
    answer carries the new version and its ETag."""
    limits = library.pipeline.settings.limits
    body = await parse_body(request, ModelUpload, limits)
    points = decode_points(body.points, limits.max_points)
    tags = None if if_match is None else parse_if_match(if_match)

    def write() -> Answer:
        out = library.add(
            body.cad_id, body.category, points, body.symmetry_classes, body.source, tags
        )
        written = ModelWritten(
            **_info(out.model).model_dump(),
            result="created" if out.created else "replaced",
            category_created=out.category_created,
        )
        status = 201 if out.created else 200
        return Answer(status, written.model_dump_json().encode(), {"ETag": _etag(out.model)})

    if idempotency_key is None:
        answer, replayed = await run_in_threadpool(write), False
    else:
        key = check_key(idempotency_key)
        fields = body.model_dump(exclude={"points"}) | {"if_match": if_match}
        digest = request_hash(fields, points)
        answer, replayed = await run_in_threadpool(library.once, key, digest, write)
    headers = answer.headers | ({REPLAYED_HEADER: "true"} if replayed else {})
    return Response(answer.body, answer.status, headers=headers, media_type="application/json")


@router.delete(
    "/models/{cad_id}",
    status_code=204,
    dependencies=WRITE,
    responses=_errors(401, 403, 404, 409, 412),
)
def delete_model(
    cad_id: str,
    library: LibraryDep,
    category: CategoryQuery = None,
    if_match: IfMatchHeader = None,
) -> Response:
    """Remove a model; removing the last model of a category removes the category. A model
    that is absent is a 404, If-Match or not (RFC 9110 13.2.1: a request that fails without its
    preconditions fails the same with them)."""
    tags = None if if_match is None else parse_if_match(if_match)
    library.delete(cad_id, category, tags)
    return Response(status_code=204)
