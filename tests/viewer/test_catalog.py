"""The catalog panel pages and filters GET /models as the API does, and previews a model."""

PLENTY = 300


def rows(viewer) -> list[str]:
    listed = viewer.by("catalog-list").locator("tr[data-testid^=model-]")
    return [row.get_attribute("data-testid").removeprefix("model-") for row in listed.all()]


def ids(page: dict) -> list[str]:
    return [m["cad_id"] for m in page["models"]]


def test_the_catalog_pages_and_filters_as_the_api_does(viewer, api):
    total = api.get("/models").json()["total"]
    assert total > 5
    limit = viewer.by("catalog-limit")
    limit.fill("5")
    limit.press("Tab")  # the change event
    viewer.wait_idle()
    assert rows(viewer) == ids(api.get("/models", params={"offset": 0, "limit": 5}).json())
    assert viewer.text("catalog-page") == f"1–5 of {total}"
    assert viewer.by("catalog-prev").is_disabled()
    viewer.click("catalog-next")
    assert rows(viewer) == ids(api.get("/models", params={"offset": 5, "limit": 5}).json())
    assert viewer.text("catalog-page") == f"6–10 of {total}"
    viewer.by("catalog-category").select_option("table")
    viewer.wait_idle()
    tables = api.get("/models", params={"category": "table", "limit": 5}).json()
    assert rows(viewer) == ids(tables)
    assert viewer.text("catalog-page") == f"1–5 of {tables['total']}"
    listed = viewer.by("catalog-list").locator("tr[data-testid^=model-]")
    assert {row.get_attribute("data-category") for row in listed.all()} == {"table"}


def test_a_catalog_model_is_previewed_in_3d(viewer):
    cad_id = rows(viewer)[0]
    viewer.click(f"preview-{cad_id}")
    assert viewer.error() is None
    assert cad_id in viewer.text("layer-preview-row")
    assert viewer.pixels(preview=viewer.colour("layer-preview-row"))["preview"] > PLENTY
