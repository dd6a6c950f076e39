"""Every failure reaches the error banner: the API's message as it answers it, with its type,
HTTP status and (503) Retry-After; a service that does not answer, and a click that cannot
work yet, get a message too."""

import json

import pytest


@pytest.mark.parametrize(
    ("name", "content"),
    [
        ("garbage.xyz", b"hello world\nthis is not a point cloud\n"),
        ("two-points.xyz", b"0 0 0\n1 1 1\n"),
    ],
    ids=["text", "two-points"],
)
def test_a_file_that_is_no_cloud_shows_the_api_message(viewer, api, tmp_path, name, content):
    path = tmp_path / name
    path.write_bytes(content)
    viewer.upload(path)
    expected = api.post("/points/decode", files={"file": (name, content)})
    assert expected.status_code == 422
    error = expected.json()["error"]
    assert viewer.text("error") == error["message"]
    assert viewer.by("error").get_attribute("data-status") == "422"
    assert viewer.by("error").get_attribute("data-type") == error["type"]
    detail = viewer.text("error-detail")
    assert "POST /points/decode" in detail and error["type"] in detail and "HTTP 422" in detail
    assert viewer.text("n-points") == "0"  # no query was loaded


def test_an_overloaded_service_shows_its_retry_after(viewer):
    # The answer the admission control gives beyond capacity (service/api/middleware/
    # admission.py), stood in for: making 7 requests wait at once would only make this slower.
    message = "the service is at capacity (2 requests running, 4 queued); retry after 7 s"
    body = {"error": {"type": "overloaded", "message": message, "request_id": "r-503"}}
    headers = {"Retry-After": "7", "X-Request-ID": "r-503"}
    viewer.page.route(
        "**/demo/scan?*",
        lambda route: route.fulfill(
            status=503, headers=headers, content_type="application/json", body=json.dumps(body)
        ),
    )
    viewer.click("demo-scan")
    assert viewer.text("error") == message
    assert viewer.by("error").get_attribute("data-status") == "503"
    detail = viewer.text("error-detail")
    assert "overloaded" in detail and "retry after 7 s" in detail and "r-503" in detail


def test_a_service_that_does_not_answer_gets_a_message(viewer):
    viewer.page.route("**/demo/scan?*", lambda route: route.abort("connectionrefused"))
    viewer.click("demo-scan")
    assert viewer.text("error").startswith("the service did not answer")
    assert viewer.by("error").get_attribute("data-type") == "network_error"


def test_register_without_a_query_says_what_to_do(viewer):
    viewer.click("register")
    assert viewer.text("error") == "Load a point cloud or take a demo scan first"
    assert viewer.by("error").get_attribute("data-status") == "client"
    viewer.by("error-dismiss").click()
    assert viewer.error() is None
