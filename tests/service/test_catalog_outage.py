"""A replica whose PostgreSQL catalog goes down and comes back: what needs the database answers
503 `catalog_unavailable` with Retry-After (never a 500), what the replica holds in memory keeps
being served, and everything works again by itself once the database is back, including the
change feed from another writer."""

import os
import time

import pytest
from fastapi.testclient import TestClient

from bench import pgserver
from index.postgres import connect
from index.store import CadModel
from model.shapes import generate
from service.api.main import create_app
from service.settings import Settings
from tests.service.conftest import fill

DEADLINE_S = 20.0  # bound on recovery; typically well under a second after the restart


@pytest.fixture
def server():
    why = pgserver.missing()
    if why:
        if os.environ.get("CI") == "true":
            pytest.fail(why)
        pytest.skip(why)
    with pgserver.LocalPostgres.start() as pg:
        yield pg


def _cloud(seed: int) -> list:
    return generate("chair", seed).sample(3000, seed=seed).tolist()


def _upload(client, cad_id: str, seed: int = 100, headers=None):
    body = {"cad_id": cad_id, "category": "chair", "points": _cloud(seed)}
    return client.post("/models", json=body, headers=headers or {})


def _until(check) -> float:
    start = time.monotonic()
    while not check():
        assert time.monotonic() - start < DEADLINE_S, "no recovery within the deadline"
        time.sleep(0.05)
    return time.monotonic() - start


def _unavailable(response) -> None:
    assert response.status_code == 503, response.text
    assert response.json()["error"]["type"] == "catalog_unavailable"
    assert "catalog database is unavailable" in response.json()["error"]["message"]
    assert int(response.headers["retry-after"]) >= 1


@pytest.mark.parametrize("mode", ["fast", "immediate"])
def test_a_database_restart_is_503_then_recovers_by_itself(server, small_index, mode):
    url = server.create_database("corsair")
    fill(url, small_index)
    # No arrays cache: every registration reads its models from the database.
    settings = Settings(catalog={"url": url, "cache_mb": 0, "geometry_cache_mb": 0},
                        limits={"min_points": 32}, reload_interval_s=0.2)  # fmt: skip
    query = {"category": "chair", "points": _cloud(7), "top_k": 1, "seed": 0}
    with TestClient(create_app(settings)) as client:
        assert _upload(client, "before").status_code == 201
        assert client.post("/register", json=query).status_code == 200
        server.stop(mode)

        _unavailable(_upload(client, "during"))
        _unavailable(client.post("/register", json=query))
        _unavailable(client.delete("/models/before"))
        _unavailable(client.post("/retrieve", json=query))  # its re-ranking reads points
        # What the replica holds in memory needs no database.
        assert client.get("/models/before").status_code == 200
        assert client.get("/ready").status_code == 200

        server.start_again()
        _until(lambda: _upload(client, "after").status_code == 201)
        assert client.post("/register", json=query).status_code == 200
        # The change feed reconnected: another writer's model reaches this replica.
        with connect(url) as catalog:
            model = catalog.model("chair", "before")
            g, extractor, scale = catalog.category_header("chair")
            elsewhere = CadModel("written-elsewhere", "chair", "test", model.xyz, model.local,
                                 model.global_)  # fmt: skip
            catalog.upsert_model(elsewhere, symmetry_classes=g, extractor=extractor, scale=scale)
        _until(lambda: client.get("/models/written-elsewhere").status_code == 200)
        assert client.get("/models/during").status_code == 404  # the 503 wrote nothing


def test_a_retried_upload_after_an_outage_is_written_once(server, small_index):
    """The SDK's retry of a 503 sends the same Idempotency-Key: once the database is back, the
    upload is written exactly once whatever the outage interrupted."""
    url = server.create_database("corsair")
    fill(url, small_index)
    settings = Settings(catalog={"url": url}, limits={"min_points": 32})
    key = {"Idempotency-Key": "retried-upload"}
    with TestClient(create_app(settings)) as client:
        server.stop("immediate")
        _unavailable(_upload(client, "retried", headers=key))
        server.start_again()
        _until(lambda: _upload(client, "retried", headers=key).status_code in (200, 201))
        replay = _upload(client, "retried", headers=key)
        assert replay.status_code == 201 and replay.headers["idempotent-replayed"] == "true"
    with connect(url) as catalog:
        assert catalog.version("chair", "retried") is not None
        changes = [c for c in catalog.changes_since(0) if c.cad_id == "retried"]
    assert len(changes) == 1
