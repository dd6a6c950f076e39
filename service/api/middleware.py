"""Pure ASGI middleware (bodies and responses stream through, unlike BaseHTTPMiddleware).

Outermost first: RequestContext (request id, access log line, request metrics), then BodyLimit
(413), then ConcurrencyLimit (503 for heavy work beyond capacity), then the app. Refusals are
made here, before any route runs, with the one error body of service/api/errors.py.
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
from starlette.routing import BaseRoute, Match, Router
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api import context
from service.api.errors import error_response
from service.api.metrics import UNMATCHED, Metrics
from service.settings import LimitSettings

access_log = logging.getLogger("corsair.access")

# The CPU-heavy operations, by method and path: limits.max_concurrent of them run at once.
HEAVY = frozenset(
    {("POST", "/retrieve"), ("POST", "/register"), ("POST", "/register/batch"), ("POST", "/models")}
)


def install(app: FastAPI, limits: LimitSettings) -> Metrics:
    """Add the middleware to `app`; its metrics are also `app.state.metrics`."""
    metrics = app.state.metrics = Metrics()
    # Each add_middleware wraps the ones added before it.
    app.add_middleware(ConcurrencyLimit, limits=limits, metrics=metrics)
    app.add_middleware(BodyLimit, max_bytes=limits.max_body_bytes, metrics=metrics)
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


class BodyLimit:
    """413 payload_too_large for a body over `max_bytes`: at once when Content-Length says so,
    else as soon as the bytes received pass the limit (a chunked body is never read in full)."""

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
