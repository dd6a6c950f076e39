"""Dependency aliases for the routes."""

import hmac
import threading
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader

from service.errors import Forbidden, NotReady, Unauthorized
from service.library import CadLibrary
from service.pipeline import Pipeline


def get_pipeline(request: Request) -> Pipeline:
    pipeline = getattr(request.app.state, "pipeline", None)
    if pipeline is None:
        raise NotReady("the service is still loading its index")
    return pipeline


PipelineDep = Annotated[Pipeline, Depends(get_pipeline)]


_library_lock = threading.Lock()


def get_library(request: Request, pipeline: PipelineDep) -> CadLibrary:
    """The app's CadLibrary, made on first use: one per pipeline, so one writer lock per app."""
    with _library_lock:
        library = getattr(request.app.state, "library", None)
        if library is None or library.pipeline is not pipeline:
            library = request.app.state.library = CadLibrary(pipeline)
    return library


LibraryDep = Annotated[CadLibrary, Depends(get_library)]

api_key_header = APIKeyHeader(
    name="X-API-Key",
    auto_error=False,
    description="CORSAIR_API_KEY; needed by POST/DELETE /models when it is set, and by reads "
    "too when CORSAIR_PROTECT_READS is true",
)
ApiKey = Annotated[str | None, Security(api_key_header)]


def _check_key(pipeline: Pipeline, given: str | None) -> None:
    key = pipeline.settings.api_key
    if key is None:
        return
    if not given:
        raise Unauthorized("this operation needs an API key: send it in the X-API-Key header")
    if not hmac.compare_digest(given.encode(), key.get_secret_value().encode()):
        raise Forbidden("the X-API-Key header does not match the configured API key")


def require_write_key(pipeline: PipelineDep, given: ApiKey) -> None:
    """401 without X-API-Key, 403 with a wrong one, when CORSAIR_API_KEY is set."""
    _check_key(pipeline, given)


def require_read_key(pipeline: PipelineDep, given: ApiKey) -> None:
    """As require_write_key, but only when CORSAIR_PROTECT_READS is true."""
    if pipeline.settings.protect_reads:
        _check_key(pipeline, given)
