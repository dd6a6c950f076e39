"""The page loads from the service alone, fast, without errors, and lists what /health says."""

import logging

log = logging.getLogger(__name__)
READY_BOUND_S = 5.0  # generous: on loopback the page is ready in well under a second


def test_root_lands_on_the_viewer_ready_and_without_errors(tabs, server, api):
    tab = tabs(server.url, "/")
    log.info("viewer ready %.3f s after navigating to /", tab.ready_s)
    assert tab.page.url == server.url + "/viewer/"
    assert tab.ready_s < READY_BOUND_S
    assert tab.console_errors == []
    assert tab.error() is None
    # Shipped whole: nothing is fetched from anywhere but the service itself.
    assert tab.requested and all(url.startswith(server.url + "/") for url in tab.requested)
    health = api.get("/health").json()
    assert health["version"] in tab.text("service-info")
    options = tab.by("category").locator("option")
    assert options.first.inner_text() == "any (category-free)"
    assert options.first.get_attribute("value") == ""
    values = [options.nth(i).get_attribute("value") for i in range(1, options.count())]
    assert values == sorted(health["categories"])
