"""The current request's id and the fields its route adds to the access log line.

The request middleware (service/api/middleware/request_context.py) starts one `RequestState`
per HTTP request and keeps it in a context variable. Sync routes run in Starlette's thread pool
on a copy of the context, which still points at the same `RequestState`, so `annotate` works
from there too.
"""

import re
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from typing import Any

# An incoming X-Request-ID is kept only when it is a short token that is safe in logs and headers.
_SAFE_ID = re.compile(r"[A-Za-z0-9._:-]{1,64}")


@dataclass
class RequestState:
    request_id: str
    metrics: Any = None  # the app's service.api.metrics.Metrics, for observe_stages
    fields: dict[str, Any] = field(default_factory=dict)  # annotate(): for the access log


_current: ContextVar[RequestState | None] = ContextVar("corsair_request", default=None)


def request_id_from(header: str | None) -> str:
    """The caller's X-Request-ID when it is a safe token, otherwise a fresh one."""
    if header and _SAFE_ID.fullmatch(header):
        return header
    return uuid.uuid4().hex


@contextmanager
def bound(state: RequestState) -> Iterator[RequestState]:
    """Make `state` the current request's for the duration of the block (the middleware's job)."""
    token = _current.set(state)
    try:
        yield state
    finally:
        _current.reset(token)


def current() -> RequestState | None:
    """The state of the request being handled; None outside a request."""
    return _current.get()


def request_id() -> str:
    """The current request's id; "" outside a request."""
    state = _current.get()
    return state.request_id if state else ""


def annotate(
    *,
    points: int | None = None,
    timing_ms: dict[str, float] | None = None,
    outcome: str | None = None,
    **more: Any,
) -> None:
    """Add fields to the current request's access log line; a no-op outside a request.

    points: the query's point count; timing_ms: stage timings (e.g. a result's `timing_ms`);
    outcome: a short word such as "ok", "failed", "low_confidence". Extra keywords are logged too.
    """
    state = _current.get()
    if state is None:
        return
    given = {"points": points, "timing_ms": timing_ms, "outcome": outcome, **more}
    state.fields.update({k: v for k, v in given.items() if v is not None})
