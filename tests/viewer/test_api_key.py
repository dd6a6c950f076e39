"""Against a service with CORSAIR_API_KEY set: the page reads without a key; adding a model
shows the 401 and 403 messages of the API until the key is entered, then adds it; delete
removes it."""

import httpx
import numpy as np

from tests.viewer.conftest import API_KEY
from tests.viewer.page import decode

CAD_ID, CATEGORY = "viewer-chair", "chair"


def test_writes_need_the_key_and_reads_do_not(tabs, key_server, tmp_path):
    tab = tabs(key_server.url)
    assert tab.error() is None
    assert tab.by("catalog-list").locator("tr[data-testid^=model-]").count() > 0
    with httpx.Client(base_url=key_server.url, timeout=60) as api:
        wire = api.get("/models/demo-chair-0001/points", params={"category": CATEGORY}).json()
        path = tmp_path / "my-chair.npy"
        np.save(path, decode(wire["points"]))
        tab.by("catalog-category").select_option(CATEGORY)
        tab.wait_idle()
        tab.by("add-model-cad-id").fill(CAD_ID)
        tab.by("add-model-category").fill(CATEGORY)
        tab.by("add-model-file").set_input_files(str(path))

        def add(key: str | None) -> httpx.Response:
            headers = {"X-API-Key": key} if key else {}
            files = {"file": (path.name, path.read_bytes())}
            data = {"cad_id": CAD_ID, "category": CATEGORY}
            return api.post("/models", files=files, data=data, headers=headers)

        tab.click("add-model-submit")
        unauthorized = add(None)
        assert unauthorized.status_code == 401
        assert tab.text("error") == unauthorized.json()["error"]["message"]
        assert tab.by("error").get_attribute("data-status") == "401"

        tab.by("api-key").fill("not-the-key")
        tab.click("add-model-submit")
        forbidden = add("not-the-key")
        assert forbidden.status_code == 403
        assert tab.text("error") == forbidden.json()["error"]["message"]
        assert tab.by("error").get_attribute("data-status") == "403"

        tab.by("api-key").fill(API_KEY)
        tab.click("add-model-submit")
        assert tab.error() is None
        assert tab.text("add-model-result").startswith(f"created {CAD_ID} in {CATEGORY}")
        assert tab.by(f"model-{CAD_ID}").is_visible()
        assert api.get(f"/models/{CAD_ID}", params={"category": CATEGORY}).status_code == 200

        tab.by(f"delete-{CAD_ID}").click()  # the first click asks for a second
        assert tab.text(f"delete-{CAD_ID}") == "Confirm delete"
        tab.click(f"delete-{CAD_ID}")
        assert tab.error() is None
        assert tab.by(f"model-{CAD_ID}").count() == 0
        assert api.get(f"/models/{CAD_ID}", params={"category": CATEGORY}).status_code == 404
