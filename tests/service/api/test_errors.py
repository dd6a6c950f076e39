"""service/api/errors.py: domain errors as HTTP answers."""

from fastapi import FastAPI
from fastapi.testclient import TestClient

from index.model_cache import StaleModel
from service.api import errors


def test_a_model_replaced_during_a_request_is_a_503_to_retry():
    app = FastAPI()
    errors.install(app)

    @app.get("/stale")
    def stale():
        raise StaleModel("model 'c1' of category 'chair' is at version 7, not 6")

    response = TestClient(app).get("/stale")
    assert response.status_code == 503
    assert response.headers["Retry-After"] == "1"
    body = response.json()["error"]
    assert body["type"] == "model_replaced"
    assert body["message"] == (
        "model 'c1' of category 'chair' is at version 7, not 6; "
        "the catalog changed during the request, retry"
    )
