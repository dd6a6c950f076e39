"""One `corsair serve` on a private copy of the small index and one headless Chromium for the
whole folder; each test opens the page in a tab of its own (the `viewer` fixture).

Skipped, with the reason, where Chromium, Playwright or the built page is missing; under
CI=true the same reasons fail instead, so CI cannot pass without running these tests.
"""

import importlib.util
import os
import shutil
from pathlib import Path

import httpx
import pytest

from bench.drill.server import start_server
from tests.viewer.page import ROOT, Viewer

CHROMIUM = Path("/usr/bin/chromium")
BUILT_PAGE = ROOT / "service" / "api" / "static" / "index.html"
# Headless, no GPU: WebGL through SwiftShader, and none of Chromium's own network traffic.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]
VIEWPORT = {"width": 1280, "height": 800}
API_KEY = "viewer-test-key"


def _missing() -> str | None:
    if not CHROMIUM.is_file():
        return f"{CHROMIUM} is missing (`make browser` installs Debian's chromium)"
    if importlib.util.find_spec("playwright") is None:
        return "the playwright package is missing (the dev extra installs it)"
    if not BUILT_PAGE.is_file():
        return f"the viewer is not built: {BUILT_PAGE.relative_to(ROOT)} (run `make viewer`)"
    return None


@pytest.fixture(scope="package", autouse=True)
def prerequisites() -> None:
    reason = _missing()
    if reason is not None:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true, and {reason}")
        pytest.skip(reason)


def _serve(small_index: Path, tmp: Path, **settings):
    server = start_server(
        shutil.copytree(small_index, tmp / "index"), tmp / "serve.log", **settings
    )
    page = httpx.get(server.url + "/viewer/", timeout=10)
    if page.status_code != 200:
        server.stop()
        pytest.fail(f"GET /viewer/ answered {page.status_code}: {page.text[:300]}")
    return server


@pytest.fixture(scope="package")
def server(prerequisites, small_index, tmp_path_factory):
    """The service the tests drive, with no API key."""
    server = _serve(small_index, tmp_path_factory.mktemp("viewer-serve"))
    yield server
    server.stop()


@pytest.fixture(scope="package")
def key_server(prerequisites, small_index, tmp_path_factory):
    """The same service with CORSAIR_API_KEY=API_KEY: writes need X-API-Key."""
    server = _serve(small_index, tmp_path_factory.mktemp("viewer-key-serve"), api_key=API_KEY)
    yield server
    server.stop()


@pytest.fixture(scope="package")
def browser(prerequisites, tmp_path_factory):
    from playwright.sync_api import sync_playwright

    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            str(profile),
            executable_path=str(CHROMIUM),
            headless=True,
            args=CHROMIUM_ARGS,
            viewport=VIEWPORT,
        )
        yield context
        context.close()


@pytest.fixture
def tabs(browser):
    """Open the page of a server (its URL) in a fresh tab, ready; at the end, each tab must be
    free of uncaught errors."""
    opened: list[Viewer] = []

    def open_tab(base_url: str, path: str = "/viewer/") -> Viewer:
        tab = Viewer(browser.new_page(), base_url)
        opened.append(tab)
        tab.ready_s = tab.open(path)
        return tab

    yield open_tab
    for tab in opened:
        tab.page.close()
    uncaught = [e for tab in opened for e in tab.page_errors]
    assert not uncaught, f"uncaught errors in the page: {uncaught}"


@pytest.fixture
def viewer(tabs, server) -> Viewer:
    """The page of `server`, ready."""
    return tabs(server.url)


@pytest.fixture
def api(server):
    """The same service for the tests' own requests: what the page must agree with."""
    with httpx.Client(base_url=server.url, timeout=60) as client:
        yield client
