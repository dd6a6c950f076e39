"""Retrieve lists the API's own ranking for the same request; a hit is previewed in 3D."""

SEED = 1
PLENTY = 300


def test_retrieve_lists_the_api_ranking_and_previews_a_hit(viewer, api):
    viewer.by("partial").check()
    viewer.by("seed").fill(str(SEED))
    viewer.click("demo-scan")
    viewer.click("retrieve")
    assert viewer.error() is None
    scan = api.get("/demo/scan", params={"partial": "true", "seed": SEED}).json()
    assert scan["partial"] and viewer.text("n-points") == str(scan["points"]["shape"][0])
    expected = api.post("/retrieve", json={"points": scan["points"], "k": 3}).json()["results"]
    hits = viewer.by("retrieval-list").locator("button")
    assert [hit.get_attribute("data-cad-id") for hit in hits.all()] == [
        h["cad_id"] for h in expected
    ]
    for i, h in enumerate(expected):  # toFixed(4) and :.4f agree (see test_register.py)
        assert f"distance {h['distance']:.4f}" in viewer.text(f"retrieval-{i}")
    query = viewer.colour("layer-query-row")
    viewer.click("retrieval-1")
    preview = viewer.colour("layer-preview-row")
    assert expected[1]["cad_id"] in viewer.text("layer-preview-row")
    alone = viewer.pixels(query=query, preview=preview)
    assert alone["preview"] > PLENTY and alone["query"] == 0, alone
    viewer.by("layer-query").check()  # the query is a tick away
    both = viewer.pixels(query=query, preview=preview)
    assert both["query"] > PLENTY and both["preview"] > PLENTY, both
