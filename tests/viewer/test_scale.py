"""A demo scan at 1.4 times its model's size, registered with "scale": "estimate" through the
page: it shows the service's s and the scale error against the truth, and draws the model at
that size over the scan."""

import numpy as np
import pytest

SEED, CATEGORY, SIZE = 3, "chair", 1.4
PLENTY = 300  # pixels of a cloud of a few hundred points, drawn 3 px wide


def test_an_estimated_scale_is_shown_and_drawn(viewer, api):
    viewer.by("category").select_option(CATEGORY)
    viewer.by("seed").fill(str(SEED))
    viewer.by("scan-size").fill(str(SIZE))
    viewer.by("scale").select_option("estimate")
    viewer.click("demo-scan")
    assert f"{SIZE}x its size" in viewer.text("query-info")
    viewer.click("register")
    assert viewer.error() is None
    params = {"category": CATEGORY, "partial": "false", "seed": SEED, "scale": SIZE}
    scan = api.get("/demo/scan", params=params).json()
    body = {"category": CATEGORY, "top_k": 3, "seed": SEED, "refine": True, "scale": "estimate"}
    answer = api.post("/register", json={"points": scan["points"], **body}).json()
    assert scan["s"] == SIZE and answer["s"] != 1.0
    assert viewer.text("cad-id") == answer["cad_id"]
    assert viewer.text("scd") == f"{answer['scd']:.5f}"
    assert viewer.text("s").startswith(f"{answer['s']:.4f}")
    shown = float(viewer.text("gt-scale"))
    assert shown == pytest.approx(100 * abs(answer["s"] / SIZE - 1), abs=0.051)
    T = np.array(answer["T"])
    np.testing.assert_allclose(T[:3, :3], answer["s"] * np.array(answer["R"]), atol=1e-9)
    # The model is drawn, posed by s R and p.
    query, cad = viewer.colour("layer-query-row"), viewer.colour("layer-cad-row")
    counts = viewer.pixels(query=query, cad=cad)
    assert counts["query"] > PLENTY and counts["cad"] > PLENTY
