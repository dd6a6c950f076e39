"""The retry policy as a table, on a mocked transport: what the server does on each try ->
how many tries the client makes and how the call ends. Sleeps are recorded, not slept, and
advance a fake clock, so the deadline is checked on the time the waits would take. And the
check against the server's limits (GET /version, read once) before a body is sent."""

import httpx
import numpy as np
import pytest

import corsair_client
from corsair_client import (
    INITIAL_RETRY_DELAY,
    APIConnectionError,
    APIStatusError,
    APITimeoutError,
    BadRequestError,
    ConflictError,
    ForbiddenError,
    NotFoundError,
    OverloadedError,
    PayloadTooLargeError,
    RequestTooLargeError,
    ServerError,
    UnauthorizedError,
    _async_client,
    _base,
    _client,
)

HEALTH = {"status": "ok", "version": "0", "extractor": "x", "categories": {"chair": 1}}
VERSION = {"service": "0", "extractor": {"name": "x", "version": "1"}, "index": {}, "libraries": {}}
INFO = {"cad_id": "a", "category": "c", "source": "s", "n_points": 1, "symmetry_classes": None}
WRITTEN = {**INFO, "result": "created", "category_created": False}
CONNECT, TIMEOUT = httpx.ConnectError("refused"), httpx.ReadTimeout("slow")


def _error(status: int, headers=None) -> httpx.Response:
    body = {"error": {"type": f"kind{status}", "message": f"says {status}", "request_id": "r1"}}
    return httpx.Response(status, json=body, headers=headers)


@pytest.fixture
def sleeps(monkeypatch) -> list[float]:
    """The waits, recorded; the clients' clock (for the deadline) is their sum."""
    slept: list[float] = []

    def sync_sleep(seconds):
        slept.append(seconds)

    async def async_sleep(seconds):
        slept.append(seconds)

    monkeypatch.setattr(_client, "sleep", sync_sleep)
    monkeypatch.setattr(_async_client, "sleep", async_sleep)
    monkeypatch.setattr(_base, "monotonic", lambda: 1000.0 + sum(slept))
    return slept


@pytest.fixture
def mocked(kind, connect, sleeps):
    """mocked(outcomes, **client kwargs) -> (client, tries): each try takes the next outcome,
    an HTTP status (an error body), a Response, or an exception to raise. GET /version (the
    limits, read before the first body is sent) answers `version` (a body, or a function that
    makes the response) and is no try; its requests are in client.version_requests."""

    def _mocked(outcomes, version=None, **kwargs):
        tries: list[httpx.Request] = []
        version_requests: list[httpx.Request] = []

        def handler(request):
            if request.url.path == "/version":
                version_requests.append(request)
                answer = VERSION if version is None else version
                return answer() if callable(answer) else _json(answer)
            tries.append(request)
            outcome = outcomes[len(tries) - 1]
            if isinstance(outcome, Exception):
                raise outcome
            if isinstance(outcome, httpx.Response):
                return outcome
            return httpx.Response(200, json=HEALTH) if outcome == 200 else _error(outcome)

        transport = httpx.MockTransport(handler)
        http = httpx.Client if kind == "sync" else httpx.AsyncClient
        client = connect(
            base_url="http://corsair.test", http_client=http(transport=transport), **kwargs
        )
        client.version_requests = version_requests
        return client, tries

    return _mocked


def _json(body: dict) -> httpx.Response:
    return httpx.Response(200, json=body)


@pytest.mark.parametrize(
    "outcomes,max_retries,tries,raises",
    [
        ([200], 2, 1, None),
        ([503, 200], 2, 2, None),
        ([429, 429, 200], 2, 3, None),
        ([500, 502, 504], 2, 3, ServerError),
        ([503, 503, 503], 2, 3, OverloadedError),
        ([408, 200], 2, 2, None),
        ([409, 200], 2, 1, ConflictError),
        ([CONNECT, 200], 2, 2, None),
        ([TIMEOUT, CONNECT, 200], 2, 3, None),
        ([CONNECT, CONNECT, CONNECT], 2, 3, APIConnectionError),
        ([TIMEOUT, TIMEOUT, TIMEOUT], 2, 3, APITimeoutError),
        ([503], 0, 1, OverloadedError),
        ([CONNECT], 0, 1, APIConnectionError),
        ([503, 503, 503, 503, 503, 200], 5, 6, None),
        # Never retried: the request itself is wrong, and will stay so.
        ([400], 2, 1, BadRequestError),
        ([401], 2, 1, UnauthorizedError),
        ([403], 2, 1, ForbiddenError),
        ([404], 2, 1, NotFoundError),
        ([413], 2, 1, PayloadTooLargeError),
        ([422], 2, 1, BadRequestError),
        ([405], 2, 1, APIStatusError),
    ],
)
def test_retry_table(mocked, sleeps, outcomes, max_retries, tries, raises):
    client, seen = mocked(outcomes, max_retries=max_retries)
    if raises is None:
        assert client.health().status == "ok"
    else:
        with pytest.raises(raises) as excinfo:
            client.health()
        assert type(excinfo.value) is raises
    assert len(seen) == tries and len(sleeps) == tries - 1


def test_backoff_doubles_with_jitter(mocked, sleeps):
    client, _ = mocked([503] * 6, max_retries=5)
    with pytest.raises(OverloadedError):
        client.health()
    for i, delay in enumerate(sleeps):
        full = min(INITIAL_RETRY_DELAY * 2**i, corsair_client.MAX_RETRY_DELAY)
        assert full * 0.75 <= delay <= full, (i, delay)


@pytest.mark.parametrize(
    "status,retry_after,expected",
    [
        (503, "3", 3.0),
        (429, "0.25", 0.25),
        (503, "3600", None),  # past MAX_RETRY_AFTER: the backoff instead
        (503, "Wed, 21 Oct 2015 07:28:00 GMT", None),  # dates are not honoured
        (503, "-1", None),
    ],
)
def test_retry_after_is_honoured(mocked, sleeps, status, retry_after, expected):
    busy = _error(status, {"Retry-After": retry_after})
    client, _ = mocked([busy, 200])
    client.health()
    if expected is None:
        assert INITIAL_RETRY_DELAY * 0.75 <= sleeps[0] <= INITIAL_RETRY_DELAY
    else:  # never earlier than asked; up to a quarter later, so a wave of clients spreads out
        assert len(sleeps) == 1 and expected <= sleeps[0] <= expected * 1.25


def test_retry_after_is_jittered_so_refused_clients_do_not_return_together(mocked, sleeps):
    busy = _error(503, {"Retry-After": "2"})
    client, _ = mocked([busy] * 40 + [200], deadline=None, max_retries=100)
    client.health()
    assert len(sleeps) == 40 and all(2.0 <= s <= 2.5 for s in sleeps)
    assert len({round(s, 6) for s in sleeps}) > 30  # spread, not one instant


# -- the deadline ----------------------------------------------------------------------------

OVERLOADED = {"Retry-After": "1"}
BUSY = "503 overloaded, Retry-After: 1"  # made afresh for each try: a Response is read once


@pytest.mark.parametrize(
    "outcomes,kwargs,tries,served",
    [
        # The default: no count, 30 s of retrying. 1 s (and up to 0.25 s of jitter) a wait.
        ([BUSY] * 40, {}, None, False),
        # Overloaded many times over, then served: within the deadline, nothing is lost.
        ([BUSY] * 12 + [200], {}, 13, True),
        # max_retries set as well: whichever runs out first.
        ([BUSY] * 12 + [200], {"max_retries": 3}, 4, False),
        ([BUSY] * 12 + [200], {"deadline": 3.0, "max_retries": 50}, None, False),
        # deadline 0: one try, no retry.
        ([BUSY, 200], {"deadline": 0}, 1, False),
        # Connections refused (a restart): the backoff, the last wait cut short at the deadline.
        ([CONNECT] * 40, {"deadline": 10.0}, 6, False),
        ([CONNECT] * 5 + [200], {"deadline": 10.0}, 6, True),
    ],
)  # fmt: skip
def test_retries_are_bounded_by_the_deadline(mocked, sleeps, outcomes, kwargs, tries, served):
    outcomes = [_error(503, OVERLOADED) if o == BUSY else o for o in outcomes]
    client, seen = mocked(outcomes, **kwargs)
    deadline = kwargs.get("deadline", corsair_client.DEFAULT_DEADLINE)
    if served:
        assert client.health().status == "ok"
    else:  # the deadline or the count ran out: the last failure is raised
        with pytest.raises((OverloadedError, APIConnectionError)):
            client.health()
    assert tries is None or len(seen) == tries
    assert len(seen) < len(outcomes) or served
    assert sum(sleeps) <= deadline + 1e-9  # no wait runs past it
    assert len(sleeps) == len(seen) - 1


def test_a_per_call_deadline_overrides_the_clients(mocked, sleeps):
    client, seen = mocked([_error(503, OVERLOADED)] * 40, deadline=60.0)
    with pytest.raises(OverloadedError):
        client.health(deadline=2.5)
    assert sum(sleeps) <= 2.5 and 2 <= len(seen) <= 3


def test_a_retry_after_longer_than_the_time_left_ends_the_call_at_once(mocked, sleeps):
    client, seen = mocked([_error(503, {"Retry-After": "5"}), 200], deadline=4.0)
    with pytest.raises(OverloadedError):
        client.health()
    assert len(seen) == 1 and sleeps == []  # not retried earlier than the server asked


@pytest.mark.parametrize(
    "kwargs", [{"deadline": -1.0}, {"deadline": float("nan")}, {"deadline": None}]
)
def test_a_deadline_must_be_seconds_or_none_with_a_count(connect, kwargs):
    with pytest.raises(ValueError):
        connect(base_url="http://corsair.test", **kwargs)
    connect(base_url="http://corsair.test", deadline=None, max_retries=2)  # a count alone


def test_retry_after_on_a_client_error_does_not_cause_a_retry(mocked, sleeps):
    client, seen = mocked([_error(400, {"Retry-After": "1"}), 200])
    with pytest.raises(BadRequestError):
        client.health()
    assert len(seen) == 1 and sleeps == []


def test_the_error_body_becomes_the_exception(mocked):
    client, _ = mocked([404])
    with pytest.raises(NotFoundError) as excinfo:
        client.health()
    err = excinfo.value
    assert (err.status_code, err.type, err.message, err.request_id) == (
        404,
        "kind404",
        "says 404",
        "r1",
    )
    assert "404 kind404: says 404 (request_id=r1)" in str(err)


def test_a_foreign_error_page_is_still_typed(mocked):
    page = httpx.Response(502, text="<html>bad gateway</html>", headers={"X-Request-ID": "p1"})
    client, _ = mocked([page], max_retries=0)
    with pytest.raises(ServerError) as excinfo:
        client.health()
    assert excinfo.value.type == "http_error" and "bad gateway" in excinfo.value.message
    assert excinfo.value.request_id == "p1"


def test_a_retried_upload_resends_the_same_body_and_headers(mocked, tmp_path):
    (tmp_path / "q.npy").write_bytes(b"not really npy")
    client, seen = mocked([503, httpx.Response(201, json=WRITTEN)], api_key="k")
    assert client.add_model(tmp_path / "q.npy", "a", "c").result == "created"
    # The same parts each time (the multipart boundary is drawn afresh).
    first, second = (
        r.read().replace(r.headers["content-type"].split("=")[-1].encode(), b"") for r in seen
    )
    assert first == second and b"not really npy" in first and b'name="cad_id"' in first
    assert all(r.headers["x-api-key"] == "k" for r in seen)


# -- 413, and the server's limits -----------------------------------------------------------

LIMITS = {"max_points": 100, "max_body_bytes": 5_000, "max_batch": 2}
LIMITED = {**VERSION, "limits": LIMITS}


@pytest.mark.parametrize("form", ["array", "lists", "file"])
def test_a_413_for_a_body_is_never_retried(mocked, sleeps, tmp_path, form):
    (tmp_path / "q.npy").write_bytes(b"x" * 100)
    points = {"array": np.zeros((50, 3)), "lists": [[0.0, 0.0, 0.0]] * 50}.get(form)
    client, seen = mocked([413, 201], version=LIMITED)
    with pytest.raises(PayloadTooLargeError) as excinfo:
        client.add_model(tmp_path / "q.npy" if points is None else points, "a", "c")
    assert excinfo.value.status_code == 413 and len(seen) == 1 and sleeps == []


@pytest.mark.parametrize(
    "call,limit,value",
    [
        (lambda c: c.register(np.zeros((101, 3)), "chair"), "max_points", 101),
        (lambda c: c.retrieve([[0.0, 0.0, 0.0]] * 101, "chair"), "max_points", 101),
        (lambda c: c.add_model(np.zeros((101, 3)), "a", "chair"), "max_points", 101),
        (lambda c: c.register_batch([{"points": np.zeros((5, 3)), "category": "chair"},
                                     {"points": np.zeros((101, 3)), "category": "chair"}]),
         "max_points", 101),
        (lambda c: c.register_batch([{"points": np.zeros((5, 3)), "category": "chair"}] * 3),
         "max_batch", 3),
        # a file the server would read: its count is unknown here, its bytes are not
        (lambda c: c.retrieve(c.big_file, "chair"), "max_body_bytes", None),
        (lambda c: c.add_model(c.big_file, "a", "chair"), "max_body_bytes", None),
    ],
)  # fmt: skip
def test_a_request_over_the_published_limits_is_refused_before_it_is_sent(
    mocked, tmp_path, call, limit, value
):
    client, seen = mocked([200], version=LIMITED)
    client.big_file = tmp_path / "big.npy"
    client.big_file.write_bytes(b"x" * 5_000)  # plus the multipart framing: over 5,000
    with pytest.raises(RequestTooLargeError) as excinfo:
        call(client)
    err = excinfo.value
    assert seen == [] and len(client.version_requests) == 1  # asked for the limits, sent nothing
    assert err.limit == limit and err.maximum == LIMITS[limit]
    assert value is None or err.value == value
    assert f"({limit} in GET /version); not sent" in str(err)
    assert err.value > err.maximum


def test_the_limits_are_read_once_and_a_request_within_them_is_sent(mocked):
    batch = [httpx.Response(200, json={"results": [], "timing_ms": {}}) for _ in range(3)]
    client, seen = mocked([*batch, 200], version=LIMITED)
    for _ in range(3):
        client.register_batch([{"points": np.zeros((100, 3)), "category": "chair"}] * 2)
    assert len(seen) == 3 and len(client.version_requests) == 1
    client.health()  # no body: no limits needed
    assert len(client.version_requests) == 1


@pytest.mark.parametrize(
    "version,asks",
    [
        (VERSION, 1),  # an older server, without limits: nothing to check, asked once
        (lambda: _error(401), 1),  # the request itself will say what is wrong with the key
        (lambda: _error(503), 2),  # not settled: asked again next time
        (lambda: httpx.Response(200, text="not json"), 1),
    ],
)  # fmt: skip
def test_unknown_limits_check_nothing(mocked, version, asks):
    written = [httpx.Response(201, json=WRITTEN) for _ in range(2)]
    client, seen = mocked(written, version=version)
    big = np.zeros((1_000, 3))
    for _ in range(2):
        client.add_model(big, "a", "c")
    assert len(seen) == 2 and len(client.version_requests) == asks


def test_check_limits_false_never_asks(mocked):
    client, seen = mocked([413], version=LIMITED, check_limits=False)
    with pytest.raises(PayloadTooLargeError):
        client.register(np.zeros((1_000, 3)), "chair")
    assert len(seen) == 1 and client.version_requests == []


def test_a_retry_says_how_long_the_call_has_been_trying(mocked, sleeps):
    """X-Corsair-Waited lets the service's queue admit it before later arrivals."""
    client, seen = mocked([_error(503, OVERLOADED), CONNECT, 200])
    client.health()
    assert "x-corsair-waited" not in seen[0].headers
    waited = [float(r.headers["x-corsair-waited"]) for r in seen[1:]]
    assert waited == pytest.approx([sleeps[0], sleeps[0] + sleeps[1]], abs=1e-3)
