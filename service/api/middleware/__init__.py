"""Pure ASGI middleware (bodies and responses stream through, unlike BaseHTTPMiddleware), one
module per concern: request_context, origins, bodies, admission.

Outermost first: RequestContext (request id, access log line, request metrics), then Cors (the
CORS headers and preflights of CORSAIR_ALLOWED_ORIGINS; only when it lists any), then
LingeringClose (an answer sent before the request body was read still reaches the client),
then CrossSiteGuard (403 for a write from another site's page), then BodyLimit (413), then
ConcurrencyLimit (503 for heavy work beyond capacity), then the app. Refusals are made here,
before any route runs, with the one error body of service/api/errors.py.
"""

from fastapi import FastAPI

from service.api.metrics import Metrics
from service.api.middleware.admission import ConcurrencyLimit
from service.api.middleware.bodies import BodyLimit, LingeringClose
from service.api.middleware.origins import Cors, CrossSiteGuard
from service.api.middleware.request_context import RequestContext
from service.settings import Settings


def install(app: FastAPI, settings: Settings) -> Metrics:
    """Add the middleware to `app`; its metrics are also `app.state.metrics`."""
    limits = settings.limits
    metrics = app.state.metrics = Metrics()
    # Each add_middleware wraps the ones added before it.
    app.add_middleware(ConcurrencyLimit, limits=limits, metrics=metrics)
    app.add_middleware(BodyLimit, max_bytes=limits.max_body_bytes, metrics=metrics)
    app.add_middleware(CrossSiteGuard, allowed_origins=settings.allowed_origins, metrics=metrics)
    app.add_middleware(LingeringClose, seconds=limits.linger_s, max_bytes=limits.linger_bytes)
    if settings.allowed_origins:
        app.add_middleware(
            Cors,
            allow_origins=settings.allowed_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Content-Type", "X-API-Key", "X-Request-ID"],
            expose_headers=["X-Request-ID", "Retry-After"],
            max_age=600,
        )
    app.add_middleware(RequestContext, router=app.router, metrics=metrics)
    return metrics
