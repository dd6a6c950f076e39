"""Two replicas (two apps, each with its pipeline, library and change follower) on one
PostgreSQL catalog: each sees the other's writes, as deltas, within a bounded wait."""

import threading
import time

import numpy as np
import psycopg
import pytest
from fastapi.testclient import TestClient

from index.postgres import connect
from index.store import CadModel
from model.shapes import generate
from service.api.main import create_app
from service.library import CadLibrary
from service.pipeline import Pipeline
from service.reload import ChangeFollower
from service.settings import Settings

DEADLINE_S = 10.0  # the bound a test waits for a replica to converge; typically milliseconds


def _settings(url: str) -> Settings:
    limits = {"min_points": 32, "max_points": 20_000}
    return Settings(catalog={"url": url}, limits=limits, reload_interval_s=0.2)


@pytest.fixture
def catalog(postgres_catalog):
    return postgres_catalog


@pytest.fixture
def replicas(catalog):
    with (
        TestClient(create_app(_settings(catalog))) as a,
        TestClient(create_app(_settings(catalog))) as b,
    ):
        yield a, b


def _cloud(category="chair", seed=100, n=3000) -> list:
    """A generated chair or table; other categories (sofa) get chairs."""
    shape = category if category in ("chair", "table") else "chair"
    return generate(shape, seed).sample(n, seed=seed).tolist()


def _upload(client, cad_id, category="chair", seed=100, headers=None):
    body = {"cad_id": cad_id, "category": category, "points": _cloud(category, seed)}
    return client.post("/models", json=body, headers=headers or {})


def _wait(check) -> None:
    deadline = time.monotonic() + DEADLINE_S
    while not check():
        assert time.monotonic() < deadline, f"the replicas did not converge in {DEADLINE_S} s"
        time.sleep(0.01)


def test_a_write_on_one_replica_is_served_by_the_other(replicas):
    a, b = replicas
    r = _upload(a, "mine")
    assert r.status_code == 201
    _wait(lambda: b.get("/models/mine").status_code == 200)
    assert b.get("/models/mine").headers["etag"] == r.headers["etag"]
    # And it is retrieved there: the other replica's FAISS rows hold it.
    query = {"category": "chair", "points": _cloud(seed=100), "k": 1}
    assert b.post("/retrieve", json=query).json()["results"][0]["cad_id"] == "mine"
    replaced = _upload(a, "mine", seed=101)
    assert replaced.status_code == 200
    _wait(lambda: b.get("/models/mine").headers["etag"] == replaced.headers["etag"])
    assert b.get("/models", params={"category": "chair"}).json()["total"] == 9


def test_a_delete_on_one_replica_is_a_404_on_the_other(replicas):
    a, b = replicas
    assert b.get("/models/demo-chair-0003").status_code == 200
    assert a.delete("/models/demo-chair-0003").status_code == 204
    _wait(lambda: b.get("/models/demo-chair-0003").status_code == 404)
    assert b.delete("/models/demo-chair-0003").status_code == 404
    # A new category's last model: the category goes on both.
    assert _upload(b, "s1", "sofa").status_code == 201
    _wait(lambda: "sofa" in a.get("/health").json()["categories"])
    assert a.delete("/models/s1").status_code == 204
    _wait(lambda: "sofa" not in b.get("/health").json()["categories"])


def test_concurrent_creates_of_one_new_category_on_both_succeed(replicas):
    a, b = replicas
    answers = {}

    def create(client, name, seed):
        answers[name] = _upload(client, name, "sofa", seed=seed)

    threads = [
        threading.Thread(target=create, args=(a, "sofa-a", 100)),
        threading.Thread(target=create, args=(b, "sofa-b", 105)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(r.status_code for r in answers.values()) == [201, 201], [
        r.text for r in answers.values()
    ]
    assert sorted(r.json()["category_created"] for r in answers.values()) == [False, True]
    for client in (a, b):
        _wait(lambda c=client: c.get("/health").json()["categories"].get("sofa") == 2)


def test_a_replay_on_the_other_replica_is_a_no_op(replicas, catalog):
    a, b = replicas
    key = {"Idempotency-Key": "upload-on-a"}
    first = _upload(a, "mine", headers=key)
    assert first.status_code == 201
    with psycopg.connect(catalog) as conn:
        before = conn.execute("SELECT max(seq) FROM changes").fetchone()
    replay = _upload(b, "mine", headers=key)
    assert (replay.status_code, replay.content) == (201, first.content)
    assert replay.headers["idempotent-replayed"] == "true"
    assert replay.headers["etag"] == first.headers["etag"]
    with psycopg.connect(catalog) as conn:
        assert conn.execute("SELECT max(seq) FROM changes").fetchone() == before
    other = _upload(b, "mine", seed=101, headers=key)
    assert other.status_code == 422 and other.json()["error"]["type"] == "idempotency_key_reused"


def _model(library: CadLibrary, cad_id: str, seed: int) -> CadModel:
    cat = library.pipeline.index.categories["chair"]
    base = cat.get("demo-chair-0000")
    rng = np.random.default_rng(seed)
    descriptor = (base.global_ + rng.normal(size=base.global_.shape)).astype(np.float32)
    return CadModel(cad_id, "chair", "test", base.xyz, base.local, descriptor)


def test_a_follower_catches_up_on_start_and_after_a_lost_connection(catalog):
    settings = _settings(catalog)
    pipeline = Pipeline.from_settings(settings)
    library = CadLibrary(pipeline)
    loaded = pipeline.index
    cat = loaded.categories["chair"]
    header = dict(symmetry_classes=cat.symmetry_classes, extractor=cat.extractor, scale=cat.scale)
    with connect(catalog) as writer:
        writer.upsert_model(_model(library, "before-start", 1), **header)  # missed: not running
        follower = ChangeFollower(library.store, library.deltas, loaded.seq, retry_s=0.1).start()
        try:
            _wait(lambda: "before-start" in pipeline.index.categories["chair"])
            assert "before-start" not in loaded.categories["chair"]  # that snapshot is unchanged
            _wait(follower.connected.is_set)
            with psycopg.connect(catalog, autocommit=True) as admin:
                killed = admin.execute(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity"
                    " WHERE query ILIKE 'LISTEN%%' AND datname = current_database()"
                ).fetchall()
            assert killed and all(row[0] for row in killed)
            writer.upsert_model(_model(library, "while-down", 2), **header)
            writer.delete_model("chair", "demo-chair-0001")
            _wait(lambda: "while-down" in pipeline.index.categories["chair"])
            _wait(lambda: "demo-chair-0001" not in pipeline.index.categories["chair"])
            hits = pipeline.index.categories["chair"].search(_model(library, "x", 2).global_, 1)
            assert hits[0][0] == "while-down"
        finally:
            follower.stop()
            library.close()


def test_a_delete_of_a_model_this_replica_has_not_seen_yet_is_not_a_404(catalog):
    """A replica that does not follow the feed (reload_interval_s 0) deletes a model that
    another replica added: it finds it in the database."""
    settings = _settings(catalog)
    deaf = settings.model_copy(update={"reload_interval_s": 0.0})
    with TestClient(create_app(settings)) as a, TestClient(create_app(deaf)) as b:
        assert _upload(a, "new-on-a").status_code == 201
        assert _upload(a, "sofa-on-a", "sofa").status_code == 201
        assert b.get("/models/new-on-a").status_code == 404  # not seen here
        assert b.delete("/models/new-on-a").status_code == 204
        assert b.delete("/models/sofa-on-a", params={"category": "sofa"}).status_code == 204
        assert b.delete("/models/new-on-a").status_code == 404
        _wait(lambda: a.get("/models/new-on-a").status_code == 404)
        _wait(lambda: "sofa" not in a.get("/health").json()["categories"])
