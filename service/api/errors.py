"""The one place where domain errors become HTTP status codes, all with the same error body."""

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from service import errors

log = logging.getLogger(__name__)

STATUS = {
    errors.InvalidPointCloud: 422,
    errors.InvalidRequest: 422,
    errors.TooManyPoints: 413,
    errors.UnknownCategory: 404,
    errors.UnknownModel: 404,
    errors.NotReady: 503,
    errors.IndexMismatch: 500,
}


def error_response(status: int, code: str, message: str) -> JSONResponse:
    return JSONResponse({"error": {"type": code, "message": message}}, status_code=status)


def status_of(exc: errors.CorsairError) -> int:
    for cls in type(exc).__mro__:
        if cls in STATUS:
            return STATUS[cls]
    return 500


def _location(loc) -> str:
    return ".".join(str(part) for part in loc if part != "body") or "body"


def install(app: FastAPI) -> None:
    @app.exception_handler(errors.CorsairError)
    async def corsair_error(_: Request, exc: errors.CorsairError) -> JSONResponse:
        return error_response(status_of(exc), exc.code, str(exc))

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        first = exc.errors()[:3]
        message = "; ".join(f"{_location(e['loc'])}: {e['msg']}" for e in first)
        return error_response(422, "invalid_request", message)

    @app.exception_handler(Exception)
    async def unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error")
        return error_response(500, "internal_error", f"{type(exc).__name__}: {exc}")
