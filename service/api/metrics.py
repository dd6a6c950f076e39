"""Prometheus metrics of one app, in a registry the app owns (so tests can build several apps).

Labels stay bounded: `route` is the route template (``/models/{cad_id}``, "unmatched" for an
unknown path), `method` one of the standard methods or "other", `stage` a pipeline stage name.
"""

from collections.abc import Mapping

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)

from service.api import context

CONTENT_TYPE = CONTENT_TYPE_LATEST
UNMATCHED = "unmatched"
REJECTION_REASONS = ("overloaded", "displaced", "payload_too_large", "cross_site_request")
METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
REQUEST_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
STAGE_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = r = CollectorRegistry()
        self.requests = Counter(
            "corsair_http_requests",
            "HTTP requests by route template, method and status code.",
            ["route", "method", "status"],
            registry=r,
        )
        self.latency = Histogram(
            "corsair_http_request_duration_seconds",
            "HTTP request latency by route template, seconds.",
            ["route"],
            buckets=REQUEST_BUCKETS_S,
            registry=r,
        )
        self.stages = Histogram(
            "corsair_stage_duration_seconds",
            "Pipeline stage latency (encode, retrieve, rerank, match, ransac, verify, refine) by "
            "route, seconds.",
            ["route", "stage"],
            buckets=STAGE_BUCKETS_S,
            registry=r,
        )
        self.in_flight = Gauge(
            "corsair_http_requests_in_flight", "HTTP requests being handled now.", registry=r
        )
        self.rejections = Counter(
            "corsair_rejections",
            "Requests refused before their handling, by reason.",
            ["reason"],
            registry=r,
        )
        for reason in REJECTION_REASONS:
            self.rejections.labels(reason)  # exported as 0 from the start
        self.heavy_running = Gauge(
            "corsair_admission_running",
            "CPU-heavy requests (/retrieve, /register, /register/batch, POST /models) holding "
            "one of the limits.max_concurrent slots now.",
            registry=r,
        )
        self.queue_depth = Gauge(
            "corsair_admission_queue_depth",
            "CPU-heavy requests waiting for a slot now, admitted in arrival order (at most "
            "limits.max_queued; beyond that, 503 overloaded).",
            registry=r,
        )

    def observe_request(self, route: str, method: str, status: int, seconds: float) -> None:
        method = method if method in METHODS else "other"
        self.requests.labels(route, method, str(status)).inc()
        self.latency.labels(route).observe(seconds)

    def observe_stages(self, route: str, timing_ms: Mapping[str, float]) -> None:
        """One observation per stage; "total" is left out (the request latency covers it)."""
        for stage, ms in timing_ms.items():
            if stage != "total" and isinstance(ms, int | float):
                self.stages.labels(route, stage).observe(ms / 1000)

    def reject(self, reason: str) -> None:
        self.rejections.labels(reason).inc()

    def admission(self, running: int, queued: int) -> None:
        """The admission queue's state: heavy requests running and waiting."""
        self.heavy_running.set(running)
        self.queue_depth.set(queued)

    def render(self) -> bytes:
        """The Prometheus text exposition of every metric of this app."""
        return generate_latest(self.registry)


def observe_stages(route: str, timing_ms: Mapping[str, float]) -> None:
    """Record the current request's stage timings (a result's `timing_ms`, milliseconds) under
    the route template `route`, e.g. ``observe_stages("/register", out.timing_ms)``. Callable
    from a sync route's thread; a no-op outside a request."""
    state = context.current()
    if state is not None and state.metrics is not None:
        state.metrics.observe_stages(route, timing_ms)
