"""Requests from web pages: the CORS headers and preflights of CORSAIR_ALLOWED_ORIGINS, and the
refusal of a write that another site's page sent (CSRF)."""

from starlette.datastructures import Headers
from starlette.middleware.cors import CORSMiddleware
from starlette.responses import Response
from starlette.types import ASGIApp, Receive, Scope, Send

from service.api import context
from service.api.errors import error_response
from service.api.metrics import Metrics
from service.settings import normal_origin

# The methods a page of another site must not use on its own (CSRF): everything but reads.
STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})


class Cors(CORSMiddleware):
    """Starlette's CORS for CORSAIR_ALLOWED_ORIGINS, whose refused preflight (an origin, method
    or header not allowed) is a 403 cross_site_request with the one error body, not plain text."""

    def preflight_response(self, request_headers: Headers) -> Response:
        response = super().preflight_response(request_headers)
        if response.status_code < 400:
            return response
        reason = bytes(response.body).decode(errors="replace")
        cors = ("access-control-", "vary")
        kept = {k: v for k, v in response.headers.items() if k.startswith(cors)}
        message = f"CORS preflight refused: {reason} (CORSAIR_ALLOWED_ORIGINS)"
        return error_response(403, "cross_site_request", message, headers=kept)


class CrossSiteGuard:
    """403 cross_site_request for a state-changing request (POST, PUT, PATCH, DELETE) that a
    browser sent from a page of another site (CSRF): its `Origin` is not this service's own
    origin (the scheme and the Host header; or X-Forwarded-Proto and X-Forwarded-Host, which a
    page cannot set without a preflight) nor listed in CORSAIR_ALLOWED_ORIGINS, or it has no
    Origin and says `Sec-Fetch-Site: cross-site`. Requests without either header (curl, the
    SDK, scripts) and the service's own pages (/docs) pass. "*" in the list lets every origin.
    """

    def __init__(self, app: ASGIApp, allowed_origins: list[str], metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics
        self.allowed = frozenset(allowed_origins)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in STATE_CHANGING or "*" in self.allowed:
            return await self.app(scope, receive, send)
        headers = Headers(scope=scope)
        origin = headers.get("origin")
        reason = None
        if origin is not None:
            normal, own = normal_origin(origin), own_origins(scope, headers)
            if normal is None or (normal not in own and normal not in self.allowed):
                reason = (
                    f"Origin {origin!r} is neither this service's own ({', '.join(own)}) nor "
                    "in CORSAIR_ALLOWED_ORIGINS"
                )
        elif headers.get("sec-fetch-site", "").lower() == "cross-site":
            reason = "it comes from a page of another site (Sec-Fetch-Site: cross-site)"
        if reason is None:
            return await self.app(scope, receive, send)
        self.metrics.reject("cross_site_request")
        context.annotate(outcome="cross_site_request")
        message = f"cross-site {scope['method']} refused: {reason}"
        return await error_response(403, "cross_site_request", message)(scope, receive, send)


def own_origins(scope: Scope, headers: Headers) -> list[str]:
    """The origins this request was addressed to: the scheme and Host, and the proxy's view
    (X-Forwarded-Proto, X-Forwarded-Host) when a proxy sent them."""
    scheme = scope.get("scheme", "http")
    host = headers.get("host")
    if host is None and scope.get("server"):
        host, port = scope["server"][0], scope["server"][1]
        host = f"{host}:{port}" if port else host
    found = []
    forwarded_proto = headers.get("x-forwarded-proto", "").split(",")[0].strip().lower()
    forwarded_host = headers.get("x-forwarded-host", "").split(",")[0].strip()
    candidates = [(scheme, host)]
    if forwarded_proto or forwarded_host:
        candidates.append((forwarded_proto or scheme, forwarded_host or host))
    for proto, where in candidates:
        normal = normal_origin(f"{proto}://{where}") if where else None
        if normal is not None and normal not in found:
            found.append(normal)
    return found
