"""Dependency aliases for the routes."""

import hmac
import threading
from typing import Annotated, Literal

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader

from service.errors import Forbidden, NotReady, Unauthorized
from service.library import CadLibrary
from service.pipeline import Pipeline
from service.settings import Settings


# The dependencies that do no blocking work are async: FastAPI runs a sync one in its thread
# pool, a round trip through a worker thread (0.1 ms) per dependency and request.
async def get_pipeline(request: Request) -> Pipeline:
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
    description="CORSAIR_API_KEY; when it is set, POST/DELETE /models need it, GET /models too "
    "with CORSAIR_PROTECT=models, every endpoint but /health and /ready with CORSAIR_PROTECT=all "
    "(and /metrics as CORSAIR_PROTECT_METRICS says)",
)
ApiKey = Annotated[str | None, Security(api_key_header)]


def _check_key(settings: Settings, given: str | None) -> None:
    key = settings.api_key
    if key is None:
        return
    if not given:
        raise Unauthorized("this operation needs an API key: send it in the X-API-Key header")
    if not hmac.compare_digest(given.encode(), key.get_secret_value().encode()):
        raise Forbidden("the X-API-Key header does not match the configured API key")


def get_settings(request: Request) -> Settings:
    """The app's settings (create_app keeps them in app.state): known before the index loads,
    so a key is checked before a 503 not_ready."""
    return request.app.state.settings


def _require_key(scope: Literal["writes", "models", "all", "metrics"]):
    async def require_key(request: Request, given: ApiKey) -> None:
        settings = get_settings(request)
        if settings.key_required(scope):
            _check_key(settings, given)

    require_key.__doc__ = f"401 without X-API-Key, 403 with a wrong one, when {scope} need it."
    return require_key


# 401 without X-API-Key, 403 with a wrong one, when CORSAIR_API_KEY is set and (Settings.
# key_required) CORSAIR_PROTECT puts the key on the endpoint.
require_write_key = _require_key("writes")  # POST/DELETE /models: whenever a key is set
require_read_key = _require_key("models")  # GET /models...: CORSAIR_PROTECT=models or all
require_key = _require_key("all")  # the others but /health, /ready: CORSAIR_PROTECT=all
require_metrics_key = _require_key("metrics")  # /metrics: CORSAIR_PROTECT_METRICS
