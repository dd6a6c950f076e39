"""bench/http_timing.py: the summary of a load run, and the bounded-load runner against real
servers (one that refuses every other request, and the app itself).

No timing is asserted: only counts and keys."""

import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest
import uvicorn

from bench.http_timing import LOAD_ENDPOINTS, Outcome, run_clients, summarise_load, time_load
from bench.pairs import make_pairs
from service.api.main import create_app


def test_summarise_load_counts_503s_apart_and_times_only_answered_requests():
    outcomes = [
        Outcome(200, 10.0),
        Outcome(200, 30.0),
        Outcome(503, 1.0, retry_after=True),
        Outcome(503, 1.0, retry_after=False),
        Outcome(500, 5.0),
        Outcome(None, 2.0),
    ]
    r = summarise_load(3, outcomes, wall_s=0.5)
    assert r["clients"] == 3 and r["requests"] == 6
    assert (r["ok"], r["status_503"], r["status_503_retry_after"], r["errors"]) == (2, 2, 1, 2)
    assert r["p50_ms"] == 20.0 and r["p99_ms"] == pytest.approx(29.8)
    assert r["throughput_rps"] == 4.0  # 2 answered in 0.5 s


class _EveryOtherRefused(BaseHTTPRequestHandler):
    """GET: 200; POST: 200 and 503 (with Retry-After) in turn, across all connections."""

    protocol_version = "HTTP/1.1"
    lock = threading.Lock()
    posts = 0

    def _answer(self, status: int, headers: dict[str, str]) -> None:
        body = b"{}"
        self.send_response(status)
        for key, value in {"content-length": str(len(body)), **headers}.items():
            self.send_header(key, value)
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self):  # noqa: N802 (http.server's name)
        self._answer(200, {})

    def do_POST(self):  # noqa: N802
        self.rfile.read(int(self.headers["content-length"]))
        with self.lock:
            type(self).posts += 1
            refuse = self.posts % 2 == 0
        if refuse:
            self._answer(503, {"Retry-After": "1"})
        else:
            self._answer(200, {})

    def log_message(self, *args):
        pass


@pytest.fixture
def fake_server():
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _EveryOtherRefused)
    _EveryOtherRefused.posts = 0
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()
    httpd.server_close()


def test_run_clients_sends_clients_x_requests_and_never_retries_a_503(fake_server):
    requests = [("/register", b'{"a": 1}'), ("/register", b'{"a": 2}')]
    outcomes, wall_s = run_clients(fake_server, requests, clients=3, per_client=4)
    assert len(outcomes) == 12 == _EveryOtherRefused.posts  # no retries: one POST each
    assert sum(o.status == 503 for o in outcomes) == 6
    assert all(o.retry_after for o in outcomes if o.status == 503)
    assert all(o.status in (200, 503) and o.ms >= 0 for o in outcomes) and wall_s > 0
    r = summarise_load(3, outcomes, wall_s)
    assert (r["ok"], r["status_503"], r["errors"]) == (6, 6, 0)


def test_run_clients_fails_loudly_when_nothing_listens():
    with socket.socket() as s:  # a port nobody listens on, once closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(httpx.ConnectError):  # the untimed connect before the start
        run_clients(f"http://127.0.0.1:{port}", [("/x", b"{}")], 1, 1)
    with pytest.raises((httpx.ConnectError, threading.BrokenBarrierError)):  # and none hangs
        run_clients(f"http://127.0.0.1:{port}", [("/x", b"{}")], 3, 1)


@pytest.fixture(scope="module")
def app_url(settings):
    """The real app on uvicorn in a thread, on the small index."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(
        uvicorn.Config(create_app(settings), log_level="warning", access_log=False)
    )
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "the test server did not start"
        time.sleep(0.02)
    yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    server.should_exit = True
    thread.join(10)


def test_time_load_against_the_app(app_url):
    pairs = make_pairs(2, 600)
    load = time_load(app_url, pairs, clients=[1, 2], per_client=2)
    assert list(load) == list(LOAD_ENDPOINTS)
    for rows in load.values():
        assert [r["clients"] for r in rows] == [1, 2]
        for r in rows:
            assert r["requests"] == 2 * r["clients"]
            assert r["ok"] + r["status_503"] == r["requests"] and r["errors"] == 0
            assert r["ok"] == 0 or r["p50_ms"] > 0
