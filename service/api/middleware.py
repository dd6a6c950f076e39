"""Pure ASGI middleware (bodies and responses stream through, unlike BaseHTTPMiddleware).

Outermost first: RequestContext (request id, access log line, request metrics), then Cors (the
CORS headers and preflights of CORSAIR_ALLOWED_ORIGINS; only when it lists any), then
LingeringClose (an answer sent before the request body was read still reaches the client),
then CrossSiteGuard (403 for a write from another site's page), then BodyLimit (413), then
ConcurrencyLimit (503 for heavy work beyond capacity), then the app. Refusals are made here,
before any route runs, with the one error body of service/api/errors.py.
"""

import asyncio
import json
import logging
import time
from collections.abc import Iterator
from urllib.parse import quote

from fastapi import FastAPI
from starlette.datastructures import Headers, MutableHeaders
from starlette.exceptions import HTTPException
from starlette.middleware.cors import CORSMiddleware
from starlette.responses import Response
from starlette.routing import BaseRoute, Match, Router
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api import context
from service.api.errors import error_response
from service.api.metrics import UNMATCHED, Metrics
from service.settings import LimitSettings, Settings, normal_origin

access_log = logging.getLogger("corsair.access")

# The CPU-heavy operations, by method and path: limits.max_concurrent of them run at once.
HEAVY = frozenset(
    {("POST", "/retrieve"), ("POST", "/register"), ("POST", "/register/batch"), ("POST", "/models")}
)


# The methods a page of another site must not use on its own (CSRF): everything but reads.
STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})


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


class RequestContext:
    """A request id per request (the caller's X-Request-ID when it is a safe token), sent back
    in X-Request-ID and kept in request.state and service.api.context; one access log line and
    the request metrics when the request ends."""

    def __init__(self, app: ASGIApp, router: Router, metrics: Metrics) -> None:
        self.app, self.router, self.metrics = app, router, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        rid = context.request_id_from(Headers(scope=scope).get("x-request-id"))
        scope.setdefault("state", {})["request_id"] = rid
        state = context.RequestState(rid, self.metrics)
        status = 500  # what the server error handler sends when no response started

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                MutableHeaders(scope=message)["X-Request-ID"] = rid
            await send(message)

        start = time.perf_counter()
        self.metrics.in_flight.inc()
        try:
            with context.bound(state):
                await self.app(scope, receive, send_with_id)
        finally:
            seconds = time.perf_counter() - start
            self.metrics.in_flight.dec()
            self.metrics.observe_request(self._route(scope), scope["method"], status, seconds)
            _log(scope, status, seconds, state)

    def _route(self, scope: Scope) -> str:
        """The route template, also for requests refused before routing; "unmatched" if none."""
        route = scope.get("route")  # set by the router
        if route is None:
            matching = (r for r in _leaf_routes(self.router.routes) if _matches(r, scope))
            route = next(matching, None)
        return getattr(route, "path", None) or UNMATCHED


def _leaf_routes(routes: list) -> Iterator[BaseRoute]:
    """Routes with a path template; recent FastAPI keeps each included router as one entry.
    (Prefixes of included routers are not applied: the app includes its routers without.)"""
    for route in routes:
        inner = getattr(route, "original_router", None)
        if inner is not None:
            yield from _leaf_routes(inner.routes)
        elif hasattr(route, "path"):
            yield route


def _matches(route: BaseRoute, scope: Scope) -> bool:
    return route.matches(scope)[0] is not Match.NONE


def _log(scope: Scope, status: int, seconds: float, state: context.RequestState) -> None:
    fields = "".join(f" {key}={_text(value)}" for key, value in state.fields.items())
    path = quote(scope["path"])  # percent-encoded: a path cannot forge log lines
    record = {
        "method": scope["method"],
        "path": path,
        "status": status,
        "duration_ms": round(1000 * seconds, 3),
        "request_id": state.request_id,
        **state.fields,
    }
    access_log.info(
        "%s %s %d %.1fms request_id=%s%s",
        scope["method"],
        path,
        status,
        1000 * seconds,
        state.request_id,
        fields,
        extra={"access": record},  # the same fields, for structured log handlers
    )


def _text(value: object) -> str:
    if isinstance(value, dict | list | tuple):
        return json.dumps(value, separators=(",", ":"), default=str)
    return str(value).replace("\n", " ")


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


class LingeringClose:
    """nginx's lingering close. An answer given before the request body was read in full (a 413
    from Content-Length, a 401, a 503 overloaded, a 422 for a content type) goes out at once,
    with `Connection: close`; then the rest of the body is read and discarded, for at most
    `seconds` and `max_bytes`, before the response ends and the server closes the connection.

    Closing a socket with unread bytes in it makes the kernel send a reset, which discards the
    answer the client has not read yet. uvicorn closes at once a connection it does not keep
    alive (the client sent `Connection: close`, as urllib does), so a client that writes its
    whole body before it reads saw "connection reset" instead of the 413, and retried.
    A client that sent `Expect: 100-continue` and was answered before it got the 100 does not
    send the body, so nothing is read then.
    """

    def __init__(self, app: ASGIApp, seconds: float, max_bytes: int) -> None:
        self.app, self.seconds, self.max_bytes = app, seconds, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        off = self.seconds <= 0 or self.max_bytes <= 0
        if scope["type"] != "http" or off or not _has_body(scope):
            return await self.app(scope, receive, send)
        body_done = asked = False  # the whole body was received / the app asked for any of it
        held = False  # the response's end, held back until the rest of the body is read

        async def receive_tracked() -> Message:
            nonlocal body_done, asked
            asked = True
            message = await receive()
            if message["type"] != "http.request" or not message.get("more_body", False):
                body_done = True
            return message

        async def send_lingering(message: Message) -> None:
            nonlocal held
            last = message["type"] == "http.response.body" and not message.get("more_body")
            if message["type"] == "http.response.start" and not body_done:
                MutableHeaders(scope=message)["Connection"] = "close"
            elif last and not body_done:
                held = True
                message = {**message, "more_body": True}  # the answer's bytes go out now
            await send(message)

        await self.app(scope, receive_tracked, send_lingering)
        if not held:
            return
        expect = Headers(scope=scope).get("expect", "").lower()
        if asked or expect != "100-continue":
            await self._discard_rest(receive)
        await send({"type": "http.response.body", "body": b"", "more_body": False})

    async def _discard_rest(self, receive: Receive) -> None:
        loop = asyncio.get_running_loop()
        deadline, read = loop.time() + self.seconds, 0
        while read < self.max_bytes:
            left = deadline - loop.time()
            if left <= 0:
                break
            try:
                message = await asyncio.wait_for(receive(), left)
            except asyncio.TimeoutError:
                break
            if message["type"] != "http.request":
                break
            read += len(message.get("body", b""))
            if not message.get("more_body", False):
                break
        context.annotate(discarded_bytes=read)


def _has_body(scope: Scope) -> bool:
    headers = Headers(scope=scope)
    return "transfer-encoding" in headers or (_content_length(scope) or 0) > 0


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


class BodyLimit:
    """413 payload_too_large for a body over `max_bytes`: at once when Content-Length says so,
    else as soon as the bytes received pass the limit (the app never gets more of a chunked
    body; LingeringClose then discards the rest)."""

    def __init__(self, app: ASGIApp, max_bytes: int, metrics: Metrics) -> None:
        self.app, self.max_bytes, self.metrics = app, max_bytes, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        message = f"the request body is larger than the limit of {self.max_bytes:,} bytes"
        declared = _content_length(scope)
        if declared is not None and declared > self.max_bytes:
            self._refused()
            response = error_response(413, "payload_too_large", message)
            return await response(scope, receive, send)
        received = 0

        async def receive_counted() -> Message:
            nonlocal received
            event = await receive()
            if event["type"] == "http.request":
                received += len(event.get("body", b""))
                if received > self.max_bytes:
                    self._refused()
                    # FastAPI re-raises an HTTPException met while reading the body, and the
                    # handler in service/api/errors.py turns 413 into payload_too_large.
                    raise HTTPException(413, message)
            return event

        await self.app(scope, receive_counted, send)

    def _refused(self) -> None:
        self.metrics.reject("payload_too_large")
        context.annotate(outcome="payload_too_large")


def _content_length(scope: Scope) -> int | None:
    try:
        return int(Headers(scope=scope)["content-length"])
    except (KeyError, ValueError):
        return None


class ConcurrencyLimit:
    """At most `max_concurrent` HEAVY requests run at once and at most `max_queued` wait for a
    slot; any more get 503 overloaded with Retry-After at once, never an unbounded queue.

    Waiting is an asyncio semaphore and the count a plain integer: both live on the event loop
    (the routes' work runs in the thread pool), so nothing here blocks the loop or needs a lock.
    """

    def __init__(self, app: ASGIApp, limits: LimitSettings, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics
        self.capacity = limits.max_concurrent + limits.max_queued
        self.retry_after_s = limits.retry_after_s
        self._slots = asyncio.Semaphore(limits.max_concurrent)
        self._admitted = 0  # heavy requests running or waiting

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or (scope["method"], scope["path"]) not in HEAVY:
            return await self.app(scope, receive, send)
        if self._admitted >= self.capacity:
            self.metrics.reject("overloaded")
            context.annotate(outcome="overloaded")
            message = (
                f"the service is at capacity ({self._admitted} requests running or queued); "
                f"retry after {self.retry_after_s} s"
            )
            headers = {"Retry-After": str(self.retry_after_s)}
            return await error_response(503, "overloaded", message, headers=headers)(
                scope, receive, send
            )
        self._admitted += 1
        try:
            async with self._slots:
                await self.app(scope, receive, send)
        finally:
            self._admitted -= 1
