"""A demo scan registered through the page: the page shows the service's own answer to the same
request (the test asks the API itself and compares), and the 3D view draws both clouds."""

import json
import os
import re

import numpy as np
import pytest

from tests.viewer.page import COLOUR_TOLERANCE, ROOT

SEED, CATEGORY = 11, "chair"  # on the small index: two posed alternatives, one other pose
TOP_K = 3
PLENTY = 300  # pixels of a cloud of a few hundred points or more, drawn 3 px wide


@pytest.fixture
def registered(viewer, api):
    """The page after Demo scan + Register (CATEGORY, seed SEED, top_k TOP_K), and the API's own
    answer to the same two requests."""
    viewer.by("category").select_option(CATEGORY)
    viewer.by("seed").fill(str(SEED))
    viewer.by("top-k").fill(str(TOP_K))
    viewer.click("demo-scan")
    viewer.click("register")
    assert viewer.error() is None
    # The page's requests: GET /demo/scan with the category, partial and seed, then
    # POST /register with the scan's points as they came and the options as entered.
    params = {"category": CATEGORY, "partial": "false", "seed": SEED}
    scan = api.get("/demo/scan", params=params).json()
    options = {"category": CATEGORY, "top_k": TOP_K, "seed": SEED, "refine": True}
    answer = api.post("/register", json={"points": scan["points"], **options}).json()
    return viewer, scan, answer


def test_the_page_shows_the_api_answer(registered):
    viewer, scan, answer = registered
    assert viewer.console_errors == []
    assert viewer.text("n-points") == str(scan["points"]["shape"][0])
    assert scan["cad_id"] in viewer.text("query-info")
    assert viewer.text("cad-id") == answer["cad_id"]
    assert viewer.text("status") == answer["status"]
    # The page writes SCD as scd.toFixed(5); Python's f"{:.5f}" rounds the same way here, as
    # both round the exact binary value and a double is never exactly halfway at 5 decimals.
    assert viewer.text("scd") == f"{answer['scd']:.5f}"
    assert viewer.text("answer-category") == answer["category"]
    assert viewer.text("inlier-ratio").startswith(f"{answer['inlier_ratio']:.3f}")
    assert viewer.by("timings").locator("[data-testid^=timing-]").count() >= 5
    warnings = viewer.by("warnings").locator("li").all_inner_texts()
    assert warnings == (answer["warnings"] or ["none"])
    # T, as JSON and as a numpy literal, is the answer's to the last bit: both sides write a
    # float as the shortest text that reads back as the same double.
    assert json.loads(viewer.text("t-json")) == answer["T"]
    numpy_text = viewer.text("t-numpy")
    assert numpy_text.startswith("np.array([[") and numpy_text.endswith("]])")
    assert _numbers(numpy_text) == list(np.ravel(answer["T"]))


def test_t_is_copied_as_shown(registered, browser):
    viewer, _, _ = registered
    browser.grant_permissions(["clipboard-read", "clipboard-write"], origin=viewer.base_url)
    copied = "() => document.querySelector('[data-testid=copy-result]').textContent !== ''"
    for what in ("t-json", "t-numpy"):
        viewer.by(f"copy-{what}").click()  # empties copy-result, then says how it went
        viewer.page.wait_for_function(copied)
        assert viewer.text("copy-result") == "copied"
        pasted = viewer.page.evaluate("() => navigator.clipboard.readText()")
        assert pasted == viewer.by(what).text_content()


def test_the_error_against_the_true_pose_is_shown(registered):
    viewer, scan, answer = registered
    R, R_true = np.array(answer["R"]), np.array(scan["R"])
    angle = np.degrees(np.arccos(np.clip((np.trace(R.T @ R_true) - 1) / 2, -1, 1)))
    shift = np.linalg.norm(np.subtract(answer["p"], scan["p"]))
    # Written with 2 and 4 decimals; acos in the browser and in numpy may differ in the last bit.
    assert float(viewer.text("gt-rotation")) == pytest.approx(angle, abs=0.006)
    assert float(viewer.text("gt-translation")) == pytest.approx(shift, abs=6e-5)


def test_the_canvas_draws_the_query_and_the_registered_model(registered):
    viewer, _, _ = registered
    query, cad = viewer.colour("layer-query-row"), viewer.colour("layer-cad-row")
    counts = viewer.pixels(query=query, cad=cad)
    assert counts["query"] > PLENTY and counts["cad"] > PLENTY, counts
    viewer.by("layer-query").uncheck()
    hidden = viewer.pixels(query=query, cad=cad)
    assert hidden["query"] < counts["query"] / 20 and hidden["cad"] > PLENTY, hidden
    if os.environ.get("CORSAIR_SCREENSHOTS") == "1":
        # Registered again, so that the timings shown are a warm service's, not the first
        # request's (which loads the encoder and the compiled kernels).
        viewer.click("register")
        viewer.by("layer-query").check()
        viewer.page.screenshot(path=str(ROOT / "docs" / "viewer.png"))


def test_an_alternative_can_be_shown_and_hidden(registered):
    viewer, _, answer = registered
    posed = [i for i, a in enumerate(answer["alternatives"]) if a["status"] == "ok"]
    assert len(answer["alternatives"]) == TOP_K - 1 and posed, answer["alternatives"]
    alternatives = viewer.by("alternatives")
    assert alternatives.locator("li").count() == len(answer["alternatives"])
    for i, alt in enumerate(answer["alternatives"]):
        assert alt["cad_id"] in viewer.text(f"alt-{i}-row")
        assert viewer.by(f"alt-{i}").count() == (1 if alt["status"] == "ok" else 0)
    i = posed[0]
    colour = viewer.colour(f"alt-{i}-row")
    before = viewer.pixels(alt=colour)["alt"]
    viewer.by(f"alt-{i}").check()
    viewer.wait_idle()  # its CAD points are fetched on the first tick
    shown = viewer.pixels(alt=colour)["alt"]
    viewer.by(f"alt-{i}").uncheck()
    again = viewer.pixels(alt=colour)["alt"]
    assert shown > before + PLENTY, (before, shown)
    assert again < shown / 20, (shown, again)


def test_other_poses_are_listed_and_drawn(registered):
    viewer, _, answer = registered
    poses = answer["other_poses"]
    assert poses, "the registration of seed SEED's scan has other poses"
    assert viewer.by("other-poses").locator("input[type=checkbox]").count() == len(poses)
    for i, pose in enumerate(poses):
        assert f"{pose['scd']:.5f}" in viewer.text(f"pose-{i}-row")
    colour = viewer.colour("pose-0-row")
    viewer.by("pose-0").check()
    viewer.wait_idle()
    assert viewer.pixels(pose=colour)["pose"] > PLENTY


def test_a_drag_orbits_and_reset_view_frames_it_again(registered):
    viewer, _, _ = registered
    framed = viewer.canvas_rgb()
    box = viewer.by("canvas").bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    viewer.page.mouse.move(x, y)
    viewer.page.mouse.down()
    viewer.page.mouse.move(x + 150, y + 40, steps=5)
    viewer.page.mouse.up()
    assert changed_pixels(viewer.canvas_rgb(), framed) > PLENTY
    viewer.click("reset-view")
    viewer.page.mouse.move(0, 0)  # off the button, which sits on the canvas and lights up
    assert changed_pixels(viewer.canvas_rgb(), framed) == 0


def changed_pixels(a: np.ndarray, b: np.ndarray) -> int:
    """Pixels that differ by more than COLOUR_TOLERANCE in a channel (the button's antialiased
    corners, drawn over the canvas, may move by 1)."""
    return int((np.abs(a - b).max(axis=-1) > COLOUR_TOLERANCE).sum())


def test_the_options_as_entered_are_the_request(viewer):
    viewer.by("seed").fill("4")
    viewer.click("demo-scan")
    viewer.by("top-k").fill("2")
    viewer.by("refine").uncheck()
    viewer.by("up").select_option("custom")
    for axis, value in zip("xyz", ("0", "0", "2"), strict=True):
        viewer.by(f"up-{axis}").fill(value)
    with viewer.page.expect_request("**/register") as sent:
        viewer.by("register").click()
    viewer.wait_idle()
    body = sent.value.post_data_json
    assert {k: v for k, v in body.items() if k != "points"} == {
        "top_k": 2,
        "seed": 4,
        "refine": False,
        "up": [0, 0, 2],
    }  # "any (category-free)": no category at all
    assert body["points"]["dtype"] == "float32"
    assert viewer.error() is None and viewer.text("status") in {"ok", "low_confidence", "failed"}


def _numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?(?:e-?\d+)?", text)]
