"""Admission of the CPU-heavy requests: a bounded number run, a bounded number wait in an
oldest-first queue, the rest get 503 at once with a Retry-After estimated from the queue's state.
"""

import asyncio
import math
import statistics
import time
from bisect import insort
from collections import deque
from dataclasses import dataclass, field

from starlette.types import ASGIApp, Receive, Scope, Send

from service.api import context
from service.api.errors import error_response
from service.api.metrics import Metrics
from service.settings import LimitSettings

# The CPU-heavy operations, by method and path: limits.max_concurrent of them run at once.
# Decoding a file samples meshes and a partial demo scan removes hidden points: heavy too.
HEAVY = frozenset(
    {
        ("POST", "/retrieve"),
        ("POST", "/register"),
        ("POST", "/register/batch"),
        ("POST", "/models"),
        ("POST", "/points/decode"),
        ("GET", "/demo/scan"),
    }
)
# How many of the latest heavy requests' service times the Retry-After estimate takes the
# median of: enough to ride out one slow outlier, few enough to follow a change of load.
SERVICE_WINDOW = 64
# Seconds a retried request says it has been trying (the SDK sends it on each retry), which
# counts as waiting in the queue. Capped: a claim can only reorder the bounded queue, never
# grow it, and no cooperating client retries for longer than this.
WAITED_HEADER = b"x-corsair-waited"
MAX_WAITED_S = 300.0


@dataclass(order=True)
class _Waiter:
    since: float  # when the request's first try would have arrived (perf_counter - waited)
    future: asyncio.Future[bool] = field(compare=False)  # True: a slot; False: displaced


class ConcurrencyLimit:
    """At most `max_concurrent` HEAVY requests run at once and at most `max_queued` wait for a
    slot; any more get 503 overloaded with Retry-After at once, never an unbounded queue.

    Fair admission. Waiting requests are admitted oldest first, and a freed slot is handed to
    the oldest waiter directly, so a newcomer never overtakes one. "Oldest" counts the time a
    retried request already spent trying (the SDK's X-Corsair-Waited header): for requests
    without it, this is arrival order. When the queue is full and a retried request has waited
    longer than the youngest waiter, that waiter is displaced (503 overloaded, as if it had
    come a moment later) and the older one takes its place: a client whose requests come back
    to back cannot keep the queue from the clients it sent away to wait, so none is starved.

    Retry-After is the time the work ahead of a refused request needs to drain: the requests
    running or queued x the median service time (slot taken to answer sent) of the last
    SERVICE_WINDOW heavy requests / max_concurrent, rounded up to whole seconds and clamped to
    [retry_after_s, retry_after_max_s]; retry_after_s until a request has been served.

    Everything lives on the event loop (the routes' work runs in the thread pool), so nothing
    here blocks the loop or needs a lock.
    """

    def __init__(self, app: ASGIApp, limits: LimitSettings, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics
        self.max_concurrent = limits.max_concurrent
        self.capacity = limits.max_concurrent + limits.max_queued
        self.retry_after_min_s = limits.retry_after_s
        self.retry_after_max_s = max(limits.retry_after_max_s, limits.retry_after_s)
        self._running = 0  # heavy requests holding a slot
        self._waiters: list[_Waiter] = []  # oldest first
        self._service_s: deque[float] = deque(maxlen=SERVICE_WINDOW)
        self._median_s: float | None = None

    @property
    def admitted(self) -> int:
        """Heavy requests running or waiting."""
        return self._running + len(self._waiters)

    def retry_after(self) -> int:
        """Whole seconds until the work ahead has drained, from the recent median service time."""
        if self._median_s is None:
            return self.retry_after_min_s
        drain = math.ceil(self.admitted * self._median_s / self.max_concurrent)
        return min(max(drain, self.retry_after_min_s), self.retry_after_max_s)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or (scope["method"], scope["path"]) not in HEAVY:
            return await self.app(scope, receive, send)
        since = time.perf_counter() - _waited(scope)
        if self.admitted >= self.capacity and not self._displace_younger_than(since):
            return await self._refuse("overloaded", scope, receive, send)
        if not await self._acquire(since):
            return await self._refuse("displaced", scope, receive, send)
        start = time.perf_counter()
        try:
            await self.app(scope, receive, send)
        finally:
            self._note_service(time.perf_counter() - start)
            self._release()

    async def _refuse(self, reason: str, scope: Scope, receive: Receive, send: Send) -> None:
        self.metrics.reject(reason)
        context.annotate(outcome="overloaded")
        seconds = self.retry_after()
        message = (
            f"the service is at capacity ({self._running} requests running, "
            f"{len(self._waiters)} queued); retry after {seconds} s"
        )
        headers = {"Retry-After": str(seconds)}
        await error_response(503, "overloaded", message, headers=headers)(scope, receive, send)

    def _displace_younger_than(self, since: float) -> bool:
        """Send the youngest waiter away when it is younger than `since`; whether one was."""
        if not self._waiters or self._waiters[-1].since <= since:
            return False
        youngest = self._waiters.pop()
        youngest.future.set_result(False)
        self._gauges()
        return True

    async def _acquire(self, since: float) -> bool:
        """Take a slot: at once when one is free and nobody waits, else in age order. False:
        displaced from the queue by an older request."""
        if self._running < self.max_concurrent and not self._waiters:
            self._running += 1
            self._gauges()
            return True
        waiter = _Waiter(since, asyncio.get_running_loop().create_future())
        insort(self._waiters, waiter)
        self._gauges()
        try:
            # Resolved by _release, which hands its slot over (_running unchanged), or by
            # _displace_younger_than.
            return await waiter.future
        except asyncio.CancelledError:
            if waiter.future.done() and not waiter.future.cancelled():
                if waiter.future.result():
                    self._release()  # the slot was handed over just as the request was cancelled
            else:
                self._waiters = [w for w in self._waiters if w is not waiter]
                self._gauges()
            raise

    def _release(self) -> None:
        """Hand the slot to the oldest live waiter, or free it."""
        while self._waiters:
            waiter = self._waiters.pop(0)
            if not waiter.future.done():
                waiter.future.set_result(True)
                self._gauges()
                return
        self._running -= 1
        self._gauges()

    def _note_service(self, seconds: float) -> None:
        self._service_s.append(seconds)
        self._median_s = statistics.median(self._service_s)

    def _gauges(self) -> None:
        self.metrics.admission(running=self._running, queued=len(self._waiters))


def _waited(scope: Scope) -> float:
    """Seconds the request says it has been retrying (X-Corsair-Waited), 0 when it says none."""
    for name, value in scope.get("headers", ()):
        if name == WAITED_HEADER:
            try:
                seconds = float(value)
            except ValueError:
                return 0.0
            return min(seconds, MAX_WAITED_S) if seconds > 0 else 0.0  # NaN: not > 0
    return 0.0
