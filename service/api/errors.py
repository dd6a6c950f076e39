"""The one place where domain errors become HTTP status codes, all with the same error body."""

import logging
from collections.abc import Mapping

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException

from index.model_cache import StaleModel
from index.store import CatalogUnavailable
from service import errors
from service.api import context

log = logging.getLogger(__name__)

STATUS = {
    errors.InvalidPointCloud: 422,
    errors.InvalidRequest: 422,
    errors.TooManyPoints: 413,
    errors.UnknownCategory: 404,
    errors.UnknownModel: 404,
    errors.NotReady: 503,
    errors.IndexMismatch: 500,
    errors.Unauthorized: 401,
    errors.Forbidden: 403,
    errors.Conflict: 409,
    errors.PreconditionFailed: 412,
    errors.IdempotencyKeyReused: 422,
    errors.ViewerNotBuilt: 404,
}


# Seconds a client is told to wait when the catalog's database is unreachable: about what a
# PostgreSQL restart takes.
CATALOG_RETRY_AFTER_S = 2

# FastAPI's detail for a JSON body it cannot decode (not UTF-8).
FASTAPI_PARSE_ERROR = "There was an error parsing the body"
# Framework errors (unknown path, wrong method, ...) by status code; others are "http_error".
HTTP_TYPES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    413: "payload_too_large",
    415: "unsupported_media_type",
    503: "unavailable",
}


def error_response(
    status: int,
    code: str,
    message: str,
    *,
    request_id: str | None = None,
    headers: Mapping[str, str] | None = None,
) -> JSONResponse:
    """The one error body, `{"error": {"type", "message", "request_id"}}`; the request id
    defaults to the current request's (service.api.context)."""
    rid = context.request_id() if request_id is None else request_id
    body = {"error": {"type": code, "message": message, "request_id": rid}}
    return JSONResponse(body, status_code=status, headers={"X-Request-ID": rid, **(headers or {})})


def _request_id(request: Request) -> str:
    """Set by the request middleware; read from the request because the 500 handler runs
    outside the middleware, after the context variable is gone."""
    return getattr(request.state, "request_id", None) or context.request_id()


def _http_message(request: Request, exc: HTTPException) -> str:
    """Starlette's bare reason phrase ("Not Found") replaced by what was not found."""
    if exc.status_code == 404 and exc.detail == "Not Found":
        return f"no endpoint at {request.url.path}"
    if exc.status_code == 405 and exc.detail == "Method Not Allowed":
        allowed = (exc.headers or {}).get("Allow", "")
        return f"{request.method} is not allowed on {request.url.path}; allowed: {allowed}"
    return str(exc.detail)


def status_of(exc: errors.CorsairError) -> int:
    for cls in type(exc).__mro__:
        if cls in STATUS:
            return STATUS[cls]
    return 500


def _location(loc) -> str:
    return ".".join(str(part) for part in loc if part != "body") or "body"


def _describe(request: Request, e: dict) -> str:
    """One validation error as `where: what`; FastAPI's JSON and content-type faults (routes
    that take a JSON body parameter) in the words parse_body uses for them."""
    if e["type"] == "json_invalid":
        return f"body is not valid JSON: {e.get('ctx', {}).get('error', e['msg'])}"
    if tuple(e["loc"]) == ("body",) and isinstance(e.get("input"), bytes):  # not parsed as JSON
        content_type = request.headers.get("content-type") or "(none)"
        return f"unsupported content type {content_type!r}; send application/json"
    return f"{_location(e['loc'])}: {e['msg']}"


def install(app: FastAPI) -> None:
    @app.exception_handler(errors.CorsairError)
    async def corsair_error(request: Request, exc: errors.CorsairError) -> JSONResponse:
        return error_response(status_of(exc), exc.code, str(exc), request_id=_request_id(request))

    @app.exception_handler(StaleModel)
    async def stale_model(request: Request, exc: StaleModel) -> JSONResponse:
        # The model was replaced between this replica's index and the fetch of its arrays:
        # the index the change feed brings next serves the new version, so retry.
        message = f"{exc}; the catalog changed during the request, retry"
        return error_response(
            503, "model_replaced", message, request_id=_request_id(request),
            headers={"Retry-After": "1"},
        )  # fmt: skip

    @app.exception_handler(CatalogUnavailable)
    async def catalog_unavailable(request: Request, exc: CatalogUnavailable) -> JSONResponse:
        # The database is down or restarting: the replica keeps serving what it holds in
        # memory (retrieval, cached models) and its pool reconnects by itself; this request
        # needed the database. A write it interrupted may have committed: the retry's
        # Idempotency-Key settles that.
        log.warning("catalog unavailable (request_id=%s): %s", _request_id(request), exc)
        message = f"{exc}; retry later"
        return error_response(
            503, "catalog_unavailable", message, request_id=_request_id(request),
            headers={"Retry-After": str(CATALOG_RETRY_AFTER_S)},
        )  # fmt: skip

    @app.exception_handler(HTTPException)
    async def http_error(request: Request, exc: HTTPException) -> JSONResponse:
        if exc.status_code == 400:
            # Only a body that cannot be parsed raises 400 here (Starlette's multipart parser,
            # FastAPI's JSON decoding): the same fault as parse_body's, so 422 invalid_request.
            detail = "not UTF-8 JSON" if exc.detail == FASTAPI_PARSE_ERROR else exc.detail
            message = f"the request body cannot be parsed: {detail}"
            return error_response(422, "invalid_request", message, request_id=_request_id(request))
        code = HTTP_TYPES.get(exc.status_code, "http_error")
        message, rid = _http_message(request, exc), _request_id(request)
        return error_response(exc.status_code, code, message, request_id=rid, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        first = exc.errors()[:3]
        message = "; ".join(_describe(request, e) for e in first)
        return error_response(422, "invalid_request", message, request_id=_request_id(request))

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        rid = _request_id(request)
        log.exception("unhandled error (request_id=%s)", rid)
        return error_response(500, "internal_error", f"{type(exc).__name__}: {exc}", request_id=rid)
