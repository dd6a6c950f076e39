"""Operations through the HTTP interface: request ids, the one error body, the body limit,
bounded concurrency, readiness, versions, metrics, the access log and `corsair config`."""

import asyncio
import json
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from fastapi import Request
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from typer.testing import CliRunner

from model.shapes import generate
from service import __version__, cli
from service.api.context import annotate
from service.api.main import create_app
from service.api.metrics import observe_stages
from service.pipeline import Pipeline

QUERY = {"category": "chair", "points": generate("chair", 0).sample(500, seed=1).tolist()}


@pytest.fixture(scope="module")
def pipeline(settings):
    return Pipeline.from_settings(settings)


def _app(settings, pipeline, **limits):
    """An app on the shared pipeline with `limits` changed, plus two probe routes."""
    changed = settings.model_copy(update={"limits": settings.limits.model_copy(update=limits)})
    app = create_app(changed, pipeline=pipeline)

    def probe(name: str) -> dict:  # a sync route: runs in the thread pool, as the real ones do
        annotate(points=123, timing_ms={"encode": 1.5}, outcome="ok")
        observe_stages("/probe/{name}", {"encode": 12.5, "ransac": 40.0, "total": 60.0})
        return {"name": name}

    async def echo(request: Request) -> dict:
        return {"bytes": len(await request.body())}

    app.add_api_route("/probe/{name}", probe, methods=["GET"])
    app.add_api_route("/echo", echo, methods=["POST"])
    return app


@pytest.fixture(scope="module")
def client(settings, pipeline):
    with TestClient(_app(settings, pipeline)) as c:
        yield c


def _error(response, status, code, match=""):
    assert response.status_code == status, response.text
    err = response.json()["error"]
    assert err["type"] == code and match in err["message"], err
    assert err["request_id"] == response.headers["X-Request-ID"]
    return err


def _samples(text):
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def _wait_for(condition, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_a_request_id_is_generated_when_none_is_sent(client):
    rid = client.get("/health").headers["X-Request-ID"]
    assert len(rid) == 32 and int(rid, 16) >= 0
    assert client.get("/health").headers["X-Request-ID"] != rid


@pytest.mark.parametrize(
    "sent,kept", [("trace-42", True), ("a" * 64, True), ("a" * 65, False), ("bad id", False)]
)
def test_a_short_safe_request_id_is_echoed_and_others_replaced(client, sent, kept):
    got = client.get("/health", headers={"X-Request-ID": sent}).headers["X-Request-ID"]
    assert (got == sent) is kept and got


@pytest.mark.parametrize(
    "method,path,body,status,code,match",
    [
        ("POST", "/retrieve", {"category": "chair"}, 422, "invalid_request", "points"),
        ("POST", "/retrieve", {**QUERY, "category": "sofa"}, 404, "unknown_category", "sofa"),
        ("GET", "/no/such/path", None, 404, "not_found", "no endpoint at /no/such/path"),
        ("GET", "/register", None, 405, "method_not_allowed", "allowed: POST"),
        ("DELETE", "/health", None, 405, "method_not_allowed", "DELETE is not allowed"),
    ],
)
def test_every_error_has_the_one_body_with_the_request_id(
    client, method, path, body, status, code, match
):
    r = client.request(method, path, json=body, headers={"X-Request-ID": "trace-7"})
    assert _error(r, status, code, match)["request_id"] == "trace-7"


def test_an_unexpected_error_is_a_500_with_the_request_id(settings, pipeline, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(pipeline, "retrieve", broken)
    with TestClient(_app(settings, pipeline), raise_server_exceptions=False) as c:
        r = c.post("/retrieve", json=QUERY, headers={"X-Request-ID": "trace-500"})
    assert _error(r, 500, "internal_error", "boom")["request_id"] == "trace-500"


@pytest.fixture(scope="module")
def small_body_client(settings, pipeline):
    with TestClient(_app(settings, pipeline, max_body_bytes=1000)) as c:
        yield c


def test_a_body_over_the_limit_is_413_from_its_content_length(small_body_client):
    raw, headers = json.dumps(QUERY).encode(), {"content-type": "application/json"}
    r = small_body_client.post("/retrieve", content=raw, headers=headers)
    _error(r, 413, "payload_too_large", "limit of 1,000 bytes")
    assert small_body_client.post("/echo", content=b"x" * 1000).json() == {"bytes": 1000}


def test_a_chunked_body_over_the_limit_is_413(small_body_client):
    chunks = iter([b"x" * 600, b"x" * 600])  # a generator: no Content-Length, chunked encoding
    r = small_body_client.post("/retrieve", content=chunks)
    _error(r, 413, "payload_too_large", "limit of 1,000 bytes")


@pytest.mark.parametrize(
    "linger_bytes,read", [(0, 3), (1000, 6), (10_000, 10)], ids=["no-linger", "capped", "all"]
)
def test_a_chunked_body_is_not_kept_past_the_limit(settings, pipeline, linger_bytes, read):
    """The app stops at the limit (3 of 10 chunks of 400 bytes); after its 413 the lingering
    close reads and discards the rest, up to linger_bytes (0: none; 1000: 3 more chunks), and
    only then ends the response, with Connection: close."""
    app = _app(settings, pipeline, max_body_bytes=1000, linger_bytes=linger_bytes)
    chunks, sent = iter([b"x" * 400] * 10), []

    async def receive():
        body = next(chunks, None)
        if body is None:
            return {"type": "http.request", "body": b"", "more_body": False}
        return {"type": "http.request", "body": body, "more_body": True}

    async def send(message):
        sent.append(message)

    headers = [(b"transfer-encoding", b"chunked")]
    scope = dict(type="http", method="POST", path="/echo", query_string=b"", headers=headers)
    asyncio.run(app(scope, receive, send))
    assert sent[0]["status"] == 413 and len(list(chunks)) == 10 - read
    assert ((b"connection", b"close") in sent[0]["headers"]) == (linger_bytes > 0)
    assert json.loads(sent[1]["body"])["error"]["type"] == "payload_too_large"
    assert sent[-1]["type"] == "http.response.body" and not sent[-1].get("more_body", False)


def _call(app, headers, receive):
    """One request straight through the ASGI app: the messages it sent."""
    sent = []

    async def send(message):
        sent.append(message)

    scope = dict(type="http", method="POST", path="/echo", query_string=b"", headers=headers)
    asyncio.run(app(scope, receive, send))
    return sent


def test_a_client_waiting_for_100_continue_is_answered_without_waiting_for_its_body(
    settings, pipeline
):
    """It was answered before it got a 100 Continue (the app never asked for the body), so it
    sends no body: nothing to discard, and the response ends at once."""
    app = _app(settings, pipeline, max_body_bytes=1000)
    calls = []

    async def receive():
        calls.append(1)
        await asyncio.sleep(60)

    headers = [(b"content-length", b"5000"), (b"expect", b"100-continue")]
    start = time.perf_counter()
    sent = _call(app, headers, receive)
    assert time.perf_counter() - start < 1 and calls == []
    assert sent[0]["status"] == 413 and not sent[-1].get("more_body", False)


def test_the_discarding_stops_at_its_time_cap(settings, pipeline):
    """A client that stalls mid-body holds the connection linger_s at most."""
    app = _app(settings, pipeline, max_body_bytes=1000, linger_s=0.2)

    async def receive():  # one chunk, then nothing
        if not receive.sent:
            receive.sent = True
            return {"type": "http.request", "body": b"x" * 100, "more_body": True}
        await asyncio.sleep(60)

    receive.sent = False
    start = time.perf_counter()
    sent = _call(app, [(b"content-length", b"5000")], receive)
    assert 0.15 < time.perf_counter() - start < 2
    assert sent[0]["status"] == 413 and not sent[-1].get("more_body", False)


@pytest.fixture
def blocked_retrieve(pipeline, monkeypatch):
    """pipeline.retrieve waits for `release`; `entered` counts the calls that started."""
    entered, release, original = threading.Semaphore(0), threading.Event(), pipeline.retrieve

    def blocking(*args, **kwargs):
        entered.release()
        release.wait(10)
        return original(*args, **kwargs)

    monkeypatch.setattr(pipeline, "retrieve", blocking)
    yield entered, release
    release.set()


def test_heavy_requests_beyond_capacity_get_503_with_retry_after(
    settings, pipeline, blocked_retrieve
):
    entered, release = blocked_retrieve
    app = _app(settings, pipeline, max_concurrent=1, max_queued=0, retry_after_s=7)
    with TestClient(app) as c, ThreadPoolExecutor(1) as pool:
        first = pool.submit(c.post, "/retrieve", json=QUERY)
        assert entered.acquire(timeout=10)  # the one slot is taken
        r = c.post("/register", json=QUERY)
        _error(r, 503, "overloaded", "retry after 7 s")
        assert r.headers["Retry-After"] == "7"
        assert c.get("/health").status_code == 200  # light requests are not limited
        release.set()
        assert first.result(timeout=10).status_code == 200
        assert c.post("/retrieve", json=QUERY).status_code == 200  # the slot is free again


def test_heavy_requests_wait_in_a_bounded_queue(settings, pipeline, blocked_retrieve):
    entered, release = blocked_retrieve
    app = _app(settings, pipeline, max_concurrent=1, max_queued=1)
    in_flight = "corsair_http_requests_in_flight"
    with TestClient(app) as c, ThreadPoolExecutor(2) as pool:
        running = pool.submit(c.post, "/retrieve", json=QUERY)
        assert entered.acquire(timeout=10)
        queued = pool.submit(c.post, "/retrieve", json=QUERY)
        _wait_for(lambda: app.state.metrics.registry.get_sample_value(in_flight) == 2)
        assert not entered.acquire(timeout=0.2)  # the second one waits for the slot
        _error(c.post("/retrieve", json=QUERY), 503, "overloaded")
        release.set()
        assert running.result(timeout=10).status_code == 200
        assert queued.result(timeout=10).status_code == 200


def test_ready_once_the_index_is_loaded(client, settings, pipeline):
    assert client.get("/ready").json() == {
        "status": "ready",
        "categories": {"chair": 8, "table": 8},
    }
    not_started = TestClient(_app(settings, pipeline))  # no lifespan: nothing loaded
    _error(not_started.get("/ready"), 503, "not_ready", "loading")


def test_version_names_service_extractor_index_and_libraries(client):
    body = client.get("/version").json()
    assert body["service"] == __version__
    assert body["extractor"] == {"name": "classical-fpfh", "version": "1"}
    assert body["extractors"]["chair"] == {"name": "classical-fpfh", "version": "1"}
    assert body["index"]["chair"]["models"] == 8
    assert body["index"]["table"]["extractor"]["name"] == "classical-fpfh"
    assert body["libraries"]["numpy"] == np.__version__
    # the limits a client checks before sending (conftest's settings: max_points 20,000)
    assert body["limits"] == {"max_points": 20_000, "max_body_bytes": 64 * 2**20, "max_batch": 16}
    assert {"numpy", "faiss", "open3d", "fastapi"} <= set(body["libraries"])


def test_metrics_count_requests_by_route_template_and_stage(settings, pipeline):
    with TestClient(_app(settings, pipeline, max_body_bytes=1000)) as c:
        for path in ("/health", "/health", "/probe/a", "/probe/b", "/nope", "/register"):
            c.get(path)
        c.post("/retrieve", content=b"x" * 2000)  # refused before routing, still labelled
        r = c.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    m = _samples(r.text)

    def requests(route, method, status):
        key = (("method", method), ("route", route), ("status", status))
        return m.get(("corsair_http_requests_total", key))

    assert requests("/health", "GET", "200") == 2
    assert requests("/probe/{name}", "GET", "200") == 2  # the template, not the raw path
    assert requests("unmatched", "GET", "404") == 1
    assert requests("/register", "GET", "405") == 1
    assert requests("/retrieve", "POST", "413") == 1
    assert m[("corsair_http_request_duration_seconds_count", (("route", "/health"),))] == 2
    ransac = (("route", "/probe/{name}"), ("stage", "ransac"))
    assert m[("corsair_stage_duration_seconds_count", ransac)] == 2
    assert not any(k[0].startswith("corsair_stage") and ("stage", "total") in k[1] for k in m)
    assert m[("corsair_rejections_total", (("reason", "payload_too_large"),))] == 1
    assert m[("corsair_rejections_total", (("reason", "overloaded"),))] == 0
    assert m[("corsair_rejections_total", (("reason", "displaced"),))] == 0
    assert m[("corsair_http_requests_in_flight", ())] == 1  # this /metrics request
    # the admission queue (test_admission.py): nothing heavy running or waiting now
    assert m[("corsair_admission_queue_depth", ())] == m[("corsair_admission_running", ())] == 0


def test_one_access_log_line_per_request(client, caplog):
    with caplog.at_level(logging.INFO, logger="corsair.access"):
        client.get("/probe/x", headers={"X-Request-ID": "log-1"})
        client.get("/nope", headers={"X-Request-ID": "log-2"})
    lines = [r for r in caplog.records if r.name == "corsair.access"]
    assert len(lines) == 2
    ok, missing = (r.getMessage() for r in lines)
    assert ok.startswith("GET /probe/x 200 ") and "request_id=log-1" in ok
    assert 'points=123 timing_ms={"encode":1.5} outcome=ok' in ok
    assert missing.startswith("GET /nope 404 ") and "request_id=log-2" in missing
    assert lines[0].access["status"] == 200 and lines[0].access["points"] == 123


def test_config_prints_the_effective_settings_with_secrets_masked(monkeypatch):
    monkeypatch.setenv("CORSAIR_API_KEY", "sekrit")
    monkeypatch.setenv("CORSAIR_LIMITS__MAX_CONCURRENT", "7")
    result = CliRunner().invoke(cli.app, ["config"])
    assert result.exit_code == 0, result.output
    assert "sekrit" not in result.output
    settings = json.loads(result.output)
    assert settings["api_key"] == "**********"
    assert settings["limits"]["max_concurrent"] == 7


def test_version_names_each_categorys_extractor(per_category_settings, chair_model):
    with TestClient(create_app(per_category_settings)) as c:
        body = c.get("/version").json()
    chair = body["extractors"]["chair"]
    assert chair["name"] == "learned-resunet-small" and chair["version"].startswith("untrained-")
    assert body["index"]["chair"]["extractor"]["version"] == chair["version"]
    assert (
        body["extractors"]["table"]
        == body["extractor"]
        == {
            "name": "classical-fpfh",
            "version": "1",
        }
    )
