"""Who may call what: the cross-site guard on writes (CSRF), CORS for CORSAIR_ALLOWED_ORIGINS,
and the API key on the endpoints CORSAIR_PROTECT names. tests/reliability/test_bad_inputs.py
runs the catalogue of refusals on every endpoint; here the rules' details."""

import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from model.shapes import generate
from service.api.main import create_app

KEY = "security-key"
QUERY = {"category": "chair", "points": generate("chair", 0).sample(500, seed=1).tolist()}
EVIL = "https://evil.example"
FRIEND = "https://robot-ui.example"


def _client(settings, **changes) -> TestClient:
    return TestClient(create_app(settings.model_copy(update={"reload_interval_s": 0, **changes})))


@pytest.fixture(scope="module")
def client(settings):
    with _client(settings) as c:
        yield c


@pytest.fixture(scope="module")
def friendly(settings):
    """CORSAIR_ALLOWED_ORIGINS lists FRIEND."""
    with _client(settings, allowed_origins=[FRIEND]) as c:
        yield c


def _exactly(response, status: int, code: str, message: str) -> None:
    assert response.status_code == status, response.text
    rid = response.headers["X-Request-ID"]
    assert response.json() == {"error": {"type": code, "message": message, "request_id": rid}}


def _refused(origin: str, own: str = "http://testserver") -> str:
    return (
        f"cross-site POST refused: Origin {origin!r} is neither this service's own ({own}) nor "
        "in CORSAIR_ALLOWED_ORIGINS"
    )


# -- the cross-site guard ----------------------------------------------------------------------


def test_the_own_origin_is_the_hosts_or_the_proxys(client):
    """Behind a proxy the page's origin is the proxy's: X-Forwarded-Proto and X-Forwarded-Host
    name it (a page cannot send them without a preflight, which is refused)."""
    proxied = {"Host": "replica:8000", "X-Forwarded-Proto": "https", "X-Forwarded-Host": "robot"}
    ok = client.post("/retrieve", json=QUERY, headers={**proxied, "Origin": "https://robot"})
    assert ok.status_code == 200, ok.text
    r = client.post("/retrieve", json=QUERY, headers={**proxied, "Origin": EVIL})
    _exactly(r, 403, "cross_site_request", _refused(EVIL, "http://replica:8000, https://robot"))
    r = client.post(
        "/retrieve", json=QUERY, headers={"Host": "robot:8000", "Origin": "http://robot"}
    )
    _exactly(r, 403, "cross_site_request", _refused("http://robot", "http://robot:8000"))


def test_a_refusal_is_counted_and_logged(client, caplog):
    before = _rejections(client)
    with caplog.at_level("INFO", logger="corsair.access"):
        client.post("/models", json={}, headers={"Origin": EVIL})
    assert _rejections(client) == before + 1
    assert "POST /models 403" in caplog.text and "outcome=cross_site_request" in caplog.text


def _rejections(client) -> float:
    for family in text_string_to_metric_families(client.get("/metrics").text):
        for sample in family.samples:
            if sample.name == "corsair_rejections_total" and sample.labels == {
                "reason": "cross_site_request"
            }:
                return sample.value
    return 0.0


def test_a_listed_origin_may_write_and_gets_cors_headers(friendly):
    r = friendly.post("/retrieve", json=QUERY, headers={"Origin": FRIEND})
    assert r.status_code == 200, r.text
    assert r.headers["access-control-allow-origin"] == FRIEND
    assert "X-Request-ID" in r.headers["access-control-expose-headers"]
    # an error answer too, so that the page can read why
    r = friendly.post(
        "/retrieve", json={}, headers={"Origin": FRIEND, "Sec-Fetch-Site": "cross-site"}
    )
    assert r.status_code == 422 and r.headers["access-control-allow-origin"] == FRIEND
    r = friendly.post("/retrieve", json=QUERY, headers={"Origin": EVIL})
    _exactly(r, 403, "cross_site_request", _refused(EVIL))
    assert "access-control-allow-origin" not in r.headers


def test_star_lets_every_origin(settings):
    with _client(settings, allowed_origins=["*"]) as c:
        r = c.post(
            "/retrieve", json=QUERY, headers={"Origin": EVIL, "Sec-Fetch-Site": "cross-site"}
        )
    assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "*"


# -- CORS preflights ---------------------------------------------------------------------------


def _preflight(client, origin: str, method: str = "POST", headers: str = "content-type"):
    return client.options(
        "/models",
        headers={
            "Origin": origin,
            "Access-Control-Request-Method": method,
            "Access-Control-Request-Headers": headers,
        },
    )


def test_a_listed_origins_preflight_is_allowed(friendly):
    r = _preflight(friendly, FRIEND, headers="content-type, x-api-key")
    assert r.status_code == 200
    assert r.headers["access-control-allow-origin"] == FRIEND
    assert set(r.headers["access-control-allow-methods"].split(", ")) == {"GET", "POST", "DELETE"}
    assert "X-API-Key" in r.headers["access-control-allow-headers"]


@pytest.mark.parametrize(
    "origin,method,headers,reason",
    [
        (EVIL, "POST", "content-type", "Disallowed CORS origin"),
        (FRIEND, "PUT", "content-type", "Disallowed CORS method"),
        (FRIEND, "POST", "x-custom", "Disallowed CORS headers"),
    ],
)
def test_any_other_preflight_is_403_with_the_one_error_body(
    friendly, origin, method, headers, reason
):
    r = _preflight(friendly, origin, method, headers)
    message = f"CORS preflight refused: {reason} (CORSAIR_ALLOWED_ORIGINS)"
    _exactly(r, 403, "cross_site_request", message)
    # a listed origin may read why; another learns nothing
    assert r.headers.get("access-control-allow-origin") == (FRIEND if origin == FRIEND else None)


def test_no_cors_by_default(client):
    """No origin is listed: no CORS middleware, so a preflight is an OPTIONS like any other."""
    r = _preflight(client, EVIL)
    assert r.status_code == 405 and r.json()["error"]["type"] == "method_not_allowed"
    assert "access-control-allow-origin" not in r.headers


# -- the API key -------------------------------------------------------------------------------

NEEDS_KEY = "this operation needs an API key: send it in the X-API-Key header"


@pytest.mark.parametrize(
    "changes,guarded,open_",
    [
        ({"protect": "models"}, ["GET /models", "GET /models/demo-chair-0001"],
         ["POST /retrieve", "GET /version", "GET /metrics", "GET /openapi.json"]),
        ({"protect": "all", "protect_metrics": False}, ["POST /retrieve", "GET /version"],
         ["GET /metrics", "GET /health", "GET /ready"]),
        ({"protect_metrics": True}, ["GET /metrics", "POST /models"],
         ["POST /retrieve", "GET /models", "GET /version", "GET /docs"]),
    ],
)  # fmt: skip
def test_protect_guards_what_it_names_and_nothing_else(settings, changes, guarded, open_):
    with _client(settings, api_key=KEY, **changes) as c:
        for line in guarded:
            method, path = line.split()
            _exactly(c.request(method, path), 401, "unauthorized", NEEDS_KEY)
        for line in open_:
            method, path = line.split()
            body = QUERY if method == "POST" else None
            assert c.request(method, path, json=body).status_code == 200, line


def test_the_key_is_documented_on_every_operation_that_can_need_it(client):
    doc = client.get("/openapi.json").json()
    secured = {
        f"{method.upper()} {path}"
        for path, ops in doc["paths"].items()
        for method, op in ops.items()
        if op.get("security") == [{"APIKeyHeader": []}]
    }
    everything = {f"{m.upper()} {p}" for p, ops in doc["paths"].items() for m in ops}
    assert everything - secured == {"GET /health", "GET /ready"}


def test_the_documentation_is_served(client):
    page = client.get("/docs")
    assert page.status_code == 200 and "/openapi.json" in page.text and "swagger" in page.text
    assert "/openapi.json" in client.get("/redoc").text
    assert client.get("/docs/oauth2-redirect").status_code == 200
    assert client.get("/openapi.json").json()["info"]["title"] == "corsair"
