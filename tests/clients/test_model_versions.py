"""The SDK's write semantics: an Idempotency-Key per add_model call, the same on its retries;
if_match on add_model and delete_model; 412 as PreconditionFailedError; versions and ETags."""

import uuid

import httpx
import numpy as np
import pytest

from corsair_client import ConflictError, PreconditionFailedError, _async_client, _client
from model.shapes import generate

INFO = {"cad_id": "a", "category": "c", "source": "s", "n_points": 1, "symmetry_classes": None}
WRITTEN = {**INFO, "version": 7, "result": "created", "category_created": False}
VERSION = {"service": "0", "extractor": {"name": "x", "version": "1"}, "index": {}, "libraries": {}}
PRECONDITION = {"error": {"type": "precondition_failed", "message": "is at version 9",
                          "request_id": "r"}}  # fmt: skip


@pytest.fixture
def mocked(kind, connect, monkeypatch):
    """mocked(outcomes) -> (client, tries): each try takes the next outcome, a Response or an
    exception to raise; waits between retries are skipped."""

    async def no_wait(_):
        return None

    monkeypatch.setattr(_client, "sleep", lambda _: None)
    monkeypatch.setattr(_async_client, "sleep", no_wait)

    def _mocked(outcomes):
        tries: list[httpx.Request] = []

        def handler(request):
            if request.url.path == "/version":
                return httpx.Response(200, json=VERSION)
            tries.append(request)
            outcome = outcomes[len(tries) - 1]
            if isinstance(outcome, Exception):
                raise outcome
            return outcome

        http = (httpx.Client if kind == "sync" else httpx.AsyncClient)(
            transport=httpx.MockTransport(handler)
        )
        return connect(base_url="http://corsair.test", http_client=http), tries

    return _mocked


def test_every_retry_of_an_upload_sends_the_same_fresh_key(mocked):
    ok = httpx.Response(201, json=WRITTEN)
    client, tries = mocked([httpx.Response(503), httpx.ConnectError("refused"), ok, ok])
    written = client.add_model(np.zeros((40, 3)), "a", "c")
    assert written.version == 7 and written.etag == '"c/a/7"'
    keys = {r.headers["idempotency-key"] for r in tries}
    assert len(tries) == 3 and len(keys) == 1
    assert uuid.UUID(keys.pop()).version == 4
    client.add_model(np.zeros((40, 3)), "a", "c")
    assert tries[3].headers["idempotency-key"] != tries[0].headers["idempotency-key"]
    assert "if-match" not in tries[0].headers


def test_a_callers_key_and_if_match_are_sent_as_given(mocked):
    ok = httpx.Response(201, json=WRITTEN)
    client, tries = mocked([httpx.Response(502), ok, httpx.Response(204)])
    client.add_model(np.zeros((40, 3)), "a", "c", idempotency_key="mine-1", if_match='"c/a/6"')
    assert [(r.headers["idempotency-key"], r.headers["if-match"]) for r in tries] == [
        ("mine-1", '"c/a/6"')
    ] * 2
    client.delete_model("a", category="c", if_match="*")
    assert tries[2].method == "DELETE" and tries[2].headers["if-match"] == "*"
    assert "idempotency-key" not in tries[2].headers


@pytest.mark.parametrize("write", ["add", "delete"])
def test_412_is_a_precondition_failed_error_and_not_retried(mocked, write):
    client, tries = mocked([httpx.Response(412, json=PRECONDITION)] * 2)
    with pytest.raises(PreconditionFailedError) as caught:
        if write == "add":
            client.add_model(np.zeros((40, 3)), "a", "c", if_match='"c/a/1"')
        else:
            client.delete_model("a", if_match='"c/a/1"')
    assert (caught.value.status_code, caught.value.type) == (412, "precondition_failed")
    assert "version 9" in caught.value.message and len(tries) == 1
    assert not isinstance(caught.value, ConflictError)


def test_answers_of_servers_before_versions_parse_with_no_version():
    from corsair_client import ModelInfo

    info = ModelInfo.model_validate(INFO)
    assert info.version is None and info.etag is None


def test_versions_and_if_match_against_the_server(connect, server, kind):
    c = connect(base_url=server.url, api_key=server.api_key)
    cad_id, cloud = f"sdk-{kind}-versioned", generate("chair", 44).sample(2000, seed=3)
    first = c.add_model(cloud, cad_id, "chair")
    got = c.get_model(cad_id, category="chair")
    assert got.version == first.version and got.etag == f'"chair/{cad_id}/{first.version}"'
    second = c.add_model(cloud, cad_id, "chair", if_match=got.etag)
    assert second.version > first.version
    with pytest.raises(PreconditionFailedError, match=f"is at version {second.version}"):
        c.add_model(cloud, cad_id, "chair", if_match=got.etag)
    with pytest.raises(PreconditionFailedError):
        c.delete_model(cad_id, category="chair", if_match=got.etag)
    # The same key again (a retry whose first answer was lost): the first answer, no write.
    key = f"sdk-{kind}-{uuid.uuid4()}"
    third = c.add_model(cloud, cad_id, "chair", idempotency_key=key)
    replay = c.add_model(cloud, cad_id, "chair", idempotency_key=key)
    assert replay == third and c.get_model(cad_id, category="chair").version == third.version
    c.delete_model(cad_id, category="chair", if_match=third.etag)
