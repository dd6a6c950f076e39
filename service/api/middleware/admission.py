"""Admission of the CPU-heavy requests: a bounded number run, a bounded number wait, the rest
get 503 at once."""

import asyncio

from starlette.types import ASGIApp, Receive, Scope, Send

from service.api import context
from service.api.errors import error_response
from service.api.metrics import Metrics
from service.settings import LimitSettings

# The CPU-heavy operations, by method and path: limits.max_concurrent of them run at once.
HEAVY = frozenset(
    {("POST", "/retrieve"), ("POST", "/register"), ("POST", "/register/batch"), ("POST", "/models")}
)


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
