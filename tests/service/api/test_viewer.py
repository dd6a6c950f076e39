"""GET / and /viewer/: the built page with its security headers, or a 404 that says how to build
it. The page itself is tested in a real browser (tests/viewer/)."""

import pytest
from fastapi.testclient import TestClient
from pydantic import SecretStr

from service.api import main
from service.api.routes import viewer


@pytest.fixture
def built(tmp_path, monkeypatch):
    (tmp_path / "index.html").write_text("<!doctype html><title>corsair</title>")
    (tmp_path / "app.js").write_text("export {};")
    monkeypatch.setattr(viewer, "STATIC_DIR", tmp_path)
    return tmp_path


def _client(settings) -> TestClient:
    return TestClient(main.create_app(settings))


def test_the_root_sends_a_browser_to_the_viewer(settings, built):
    with _client(settings) as c:
        r = c.get("/", follow_redirects=False)
        assert r.status_code == 307 and r.headers["location"] == "/viewer/"
        page = c.get("/")
        assert page.status_code == 200 and "<title>corsair</title>" in page.text


def test_the_page_and_its_assets_come_with_headers_that_keep_them_to_this_origin(settings, built):
    with _client(settings) as c:
        for path, kind in (("/viewer/", "text/html"), ("/viewer/app.js", "javascript")):
            r = c.get(path)
            assert r.status_code == 200 and kind in r.headers["content-type"]
            csp = r.headers["content-security-policy"]
            assert "script-src 'self'" in csp and "connect-src 'self'" in csp
            assert r.headers["x-content-type-options"] == "nosniff"
        assert c.get("/viewer/../pyproject.toml").status_code == 404


def test_behind_a_root_path_the_redirect_keeps_it(settings, built):
    with TestClient(main.create_app(settings), root_path="/corsair") as c:
        r = c.get("/", follow_redirects=False)
        assert r.headers["location"] == "/corsair/viewer/"


def test_the_page_is_open_when_every_endpoint_needs_the_key(settings, built):
    keyed = settings.model_copy(update={"api_key": SecretStr("k"), "protect": "all"})
    with _client(keyed) as c:
        assert c.get("/viewer/").status_code == 200
        assert c.get("/health").status_code == 200
        assert c.get("/demo/scan").status_code == 401


def test_without_a_build_the_viewer_says_how_to_make_one(settings, tmp_path, monkeypatch):
    monkeypatch.setattr(viewer, "STATIC_DIR", tmp_path / "missing")
    with _client(settings) as c:
        r = c.get("/viewer/")
        assert r.status_code == 404
        error = r.json()["error"]
        assert error["type"] == "viewer_not_built" and "make viewer" in error["message"]
        assert c.get("/", follow_redirects=False).status_code == 307
