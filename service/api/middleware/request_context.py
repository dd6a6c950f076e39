"""The outermost layer: a request id per request, one access log line and the request metrics."""

import json
import logging
import time
from collections.abc import Iterator
from urllib.parse import quote

from starlette.datastructures import Headers, MutableHeaders
from starlette.routing import BaseRoute, Match, Router
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api import context
from service.api.metrics import UNMATCHED, Metrics

access_log = logging.getLogger("corsair.access")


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
    if not access_log.isEnabledFor(logging.INFO):
        return  # the line and its record cost 0.05 ms to build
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
