"""The server's limits, from the SDK against real in-process servers (conftest.py), sync and
async alike: GET /version publishes them, the client reads them once and refuses a request over
them before sending it (RequestTooLargeError), and a 413 the server does send is never retried.
The body-size 413 comes from a server with a 1 MiB body limit. (tests/reliability/
test_bad_inputs.py sends such bodies with urllib to a `corsair serve`: the lingering close.)"""

import shutil

import httpx
import numpy as np
import pytest

from corsair_client import Limits, PayloadTooLargeError, RequestTooLargeError
from model.shapes import generate
from service.settings import Settings
from tests.clients.conftest import serving

BODY_LIMIT = 2**20
OVER_THE_BODY_LIMIT = np.zeros((200_000, 3))  # 2.4 MB of float32, 3.2 MB as base64


@pytest.fixture(scope="module")
def small_body_server(small_index, tmp_path_factory):
    """max_body_bytes 1 MiB, max_points 1,000,000: a big cloud is over the bytes only."""
    index = shutil.copytree(small_index, tmp_path_factory.mktemp("limits") / "index")
    limits = {"min_points": 32, "max_points": 1_000_000, "max_body_bytes": BODY_LIMIT}
    with serving(Settings(index_dir=index, reload_interval_s=0, limits=limits)) as url:
        yield url


@pytest.fixture
def counted(kind, connect):
    """counted(**client kwargs) -> (client, sent): every request the client sent, in order."""

    def _counted(**kwargs):
        sent: list[str] = []
        if kind == "sync":
            http = httpx.Client(event_hooks={"request": [lambda r: sent.append(_line(r))]})
        else:

            async def record(request):
                sent.append(_line(request))

            http = httpx.AsyncClient(event_hooks={"request": [record]})
        return connect(http_client=http, **kwargs), sent

    return _counted


def _line(request: httpx.Request) -> str:
    return f"{request.method} {request.url.path}"


def test_version_publishes_the_limits(connect, server, small_body_server):
    assert connect(base_url=server.url).version().limits == Limits(
        max_points=server.max_points, max_body_bytes=64 * 2**20, max_batch=16
    )
    limits = connect(base_url=small_body_server).version().limits
    assert limits.max_body_bytes == BODY_LIMIT and limits.max_points == 1_000_000


def test_a_cloud_over_max_points_is_refused_before_it_is_sent(counted, server):
    client, sent = counted(base_url=server.url, api_key=server.api_key)
    too_many = np.zeros((server.max_points + 1, 3))
    for call in (
        lambda: client.register(too_many, "chair"),
        lambda: client.retrieve(too_many.tolist(), "chair"),
        lambda: client.add_model(too_many, "too-many", "chair"),
        lambda: client.register_batch([{"points": too_many, "category": "chair"}]),
    ):
        with pytest.raises(RequestTooLargeError) as excinfo:
            call()
        err = excinfo.value
        assert (err.limit, err.value, err.maximum) == ("max_points", 20_001, 20_000)
        assert "a cloud of 20,001 points; the server takes at most 20,000 (max_points in GET " \
            "/version); not sent" in str(err)  # fmt: skip
    assert sent == ["GET /version"]  # the limits, read once; not one body went out
    at_the_limit = generate("chair", 3).sample(server.max_points, seed=1)
    assert client.retrieve(at_the_limit, "chair").results  # within the limits: sent
    assert sent == ["GET /version", "POST /retrieve"]


def test_a_body_over_max_body_bytes_is_refused_before_it_is_sent(counted, small_body_server):
    client, sent = counted(base_url=small_body_server)
    with pytest.raises(RequestTooLargeError) as excinfo:
        client.register(OVER_THE_BODY_LIMIT, "chair")
    err = excinfo.value
    assert err.limit == "max_body_bytes" and err.maximum == BODY_LIMIT
    assert err.value > BODY_LIMIT
    assert f"the server takes at most {BODY_LIMIT:,} (max_body_bytes in GET /version)" in str(err)
    assert sent == ["GET /version"]


def test_a_413_for_too_many_points_is_not_retried(counted, server):
    client, sent = counted(base_url=server.url, check_limits=False, max_retries=2)
    with pytest.raises(PayloadTooLargeError) as excinfo:
        client.register(np.zeros((20_001, 3)), "chair")
    err = excinfo.value
    assert (err.status_code, err.type) == (413, "too_many_points")
    assert err.message == "points has 20001 points; the limit is 20000"
    assert err.request_id == err.response.headers["x-request-id"]
    assert sent == ["POST /register"]  # one try: a 413 is never retried


def test_a_413_for_the_body_size_reaches_the_client_and_is_not_retried(counted, small_body_server):
    """httpx writes all 3.2 MB before it reads the 413 that was sent at once."""
    client, sent = counted(base_url=small_body_server, check_limits=False, max_retries=2)
    with pytest.raises(PayloadTooLargeError) as excinfo:
        client.register(OVER_THE_BODY_LIMIT, "chair")
    err = excinfo.value
    assert (err.status_code, err.type) == (413, "payload_too_large")
    assert err.message == "the request body is larger than the limit of 1,048,576 bytes"
    assert err.response.headers["connection"] == "close"
    assert sent == ["POST /register"]
    assert client.health().status == "ok"  # and the client goes on, on a new connection
