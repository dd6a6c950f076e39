"""Versions, ETags, If-Match and Idempotency-Key of POST/DELETE /models, on a private copy of
the small index in each store (a folder, PostgreSQL; tests/service/conftest.py): the exact
codes, headers and bodies, and what reaches the store."""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import psycopg
import pytest
from fastapi.testclient import TestClient

from model.shapes import generate
from service.api.main import create_app
from service.settings import Settings


@pytest.fixture
def index_dir(small_index, tmp_path):
    return shutil.copytree(small_index, tmp_path / "index")


def _client(location, raise_server_exceptions=True, **settings) -> TestClient:
    """A client of the catalog at `location` (a folder or a postgresql:// URL)."""
    settings.setdefault("limits", {"min_points": 32, "max_points": 20_000})
    if str(location).startswith("postgresql://"):
        config = Settings(catalog={"url": location}, **settings)
    else:
        config = Settings(index_dir=location, **settings)
    return TestClient(create_app(config), raise_server_exceptions=raise_server_exceptions)


@pytest.fixture
def client(catalog):
    with _client(catalog, api_key=None) as c:
        yield c


def _cloud(seed=100) -> list:
    return generate("chair", seed).sample(3000, seed=seed).tolist()


def _upload(client, cad_id="mine", seed=100, headers=None, **extra):
    body = {"cad_id": cad_id, "category": "chair", "points": _cloud(seed), **extra}
    return client.post("/models", json=body, headers=headers or {})


def _error(response, status, code, message):
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert (error["type"], error["message"]) == (code, message)


def _snapshot(location):
    """What the store holds. A folder: every file and folder under it, with its mtime and
    content hash; a database: every model's version and every change and idempotency key."""
    if str(location).startswith("postgresql://"):
        with psycopg.connect(location) as conn:
            return [
                conn.execute(f"SELECT {cols} FROM {table} ORDER BY 1, 2").fetchall()
                for table, cols in (("models", "category, cad_id, version, updated_at"),
                                    ("changes", "seq, cad_id, kind, version"),
                                    ("idempotency", "key, request_hash, result"))
            ]  # fmt: skip
    folder = Path(location)
    return sorted(
        (str(p.relative_to(folder)), p.stat().st_mtime_ns,
         hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "")
        for p in folder.rglob("*")
    )  # fmt: skip


def test_every_write_bumps_the_version_and_answers_carry_it_with_the_etag(client):
    first = _upload(client)
    assert first.status_code == 201
    v1 = first.json()["version"]
    assert first.headers["etag"] == f'"chair/mine/{v1}"'
    got = client.get("/models/mine")
    assert got.json()["version"] == v1 and got.headers["etag"] == first.headers["etag"]
    second = _upload(client, seed=101)
    assert second.status_code == 200 and second.json()["version"] > v1
    assert second.headers["etag"] == f'"chair/mine/{second.json()["version"]}"'
    listed = client.get("/models", params={"category": "chair", "limit": 100}).json()["models"]
    assert {m["cad_id"]: m["version"] for m in listed}["mine"] == second.json()["version"]
    assert all(type(m["version"]) is int and m["version"] >= 1 for m in listed)


def test_if_match_on_post_writes_only_over_the_named_version(client):
    etag = _upload(client).headers["etag"]
    version = int(etag.strip('"').rsplit("/", 1)[1])
    stale = f'"chair/mine/{version - 1}"'
    message = (
        f"model 'mine' of category 'chair' is at version {version} (ETag {etag}), which "
        "If-Match does not name"
    )
    for given in (stale, f"W/{etag}", f'"table/mine/{version}"', "garbage"):
        _error(_upload(client, headers={"If-Match": given}), 412, "precondition_failed", message)
    assert client.get("/models/mine").headers["etag"] == etag  # nothing written
    ok = _upload(client, seed=101, headers={"If-Match": f"{stale}, {etag}"})
    assert ok.status_code == 200 and ok.json()["version"] > version
    now = f"version {ok.json()['version']} (ETag {ok.headers['etag']})"
    moved_on = message.replace(f"version {version} (ETag {etag})", now)
    _error(_upload(client, headers={"If-Match": etag}), 412, "precondition_failed", moved_on)
    assert _upload(client, headers={"If-Match": "*"}).status_code == 200


def test_if_match_star_needs_the_model_to_exist(client):
    missing = "model 'new' of category 'chair' does not exist; If-Match needs a current version"
    _error(_upload(client, "new", headers={"If-Match": "*"}), 412, "precondition_failed", missing)
    _error(client.get("/models/new"), 404, "unknown_model", "cad_id 'new' is not in the index")
    assert _upload(client, "new").status_code == 201


def test_if_match_on_delete(client):
    etag = client.get("/models/demo-chair-0001").headers["etag"]
    r = client.delete("/models/demo-chair-0001", headers={"If-Match": '"chair/demo-chair-0001/0"'})
    version = etag.strip('"').rsplit("/", 1)[1]
    _error(r, 412, "precondition_failed",
           f"model 'demo-chair-0001' of category 'chair' is at version {version} (ETag {etag}), "
           "which If-Match does not name")  # fmt: skip
    assert client.get("/models/demo-chair-0001").status_code == 200
    assert client.delete("/models/demo-chair-0001", headers={"If-Match": etag}).status_code == 204
    # Absent: a 404 with or without a precondition (RFC 9110 13.2.1).
    for given in (etag, "*"):
        _error(client.delete("/models/demo-chair-0001", headers={"If-Match": given}), 404,
               "unknown_model", "cad_id 'demo-chair-0001' is not in the index")  # fmt: skip
    assert client.delete("/models/demo-chair-0002", headers={"If-Match": "*"}).status_code == 204


def test_a_replay_returns_the_first_answer_byte_for_byte_and_writes_nothing(client, catalog):
    key = {"Idempotency-Key": "upload-1"}
    first = _upload(client, headers=key)
    assert first.status_code == 201 and "idempotent-replayed" not in first.headers
    before = _snapshot(catalog)
    replay = _upload(client, headers=key)
    assert (replay.status_code, replay.content) == (201, first.content)
    assert replay.headers["etag"] == first.headers["etag"]
    assert replay.headers["idempotent-replayed"] == "true"
    assert _snapshot(catalog) == before
    # The same cloud as base64 float32 is the same request.
    from service.api.points import encode_points

    wire = encode_points(np.asarray(_cloud(), dtype=np.float32))
    body = {"cad_id": "mine", "category": "chair", "points": wire}
    again = client.post("/models", json=body, headers=key)
    assert (again.status_code, again.content) == (201, first.content)
    assert _snapshot(catalog) == before


def test_a_key_reused_for_another_request_is_422_and_writes_nothing(client, catalog):
    key = {"Idempotency-Key": "upload-2"}
    assert _upload(client, headers=key).status_code == 201
    before = _snapshot(catalog)
    message = (
        "Idempotency-Key 'upload-2' was already used for a different request; send a fresh "
        "key for a new upload"
    )
    _error(_upload(client, seed=101, headers=key), 422, "idempotency_key_reused", message)
    _error(_upload(client, headers=key, source="other"), 422, "idempotency_key_reused", message)
    assert _snapshot(catalog) == before


def test_an_old_retry_never_overwrites_a_newer_upload(client):
    """nginx or the SDK resends the first upload after a newer one of the same cad_id landed."""
    first = _upload(client, source="first", headers={"Idempotency-Key": "a"})
    newer = _upload(client, seed=101, source="newer", headers={"Idempotency-Key": "b"})
    assert newer.status_code == 200
    retry = _upload(client, source="first", headers={"Idempotency-Key": "a"})
    assert (retry.status_code, retry.content) == (201, first.content)
    got = client.get("/models/mine").json()
    assert (got["source"], got["version"]) == ("newer", newer.json()["version"])


def test_a_failed_first_try_leaves_the_key_free_for_its_retry(catalog, monkeypatch):
    def crash(*_):
        raise OSError("disk full")

    postgres = catalog.startswith("postgresql://")
    where = "index.postgres.writes._write_model" if postgres else "index.store._write_json_atomic"
    with _client(catalog, limits={"max_points": 20_000}, raise_server_exceptions=False) as c:
        monkeypatch.setattr(where, crash)
        assert _upload(c, headers={"Idempotency-Key": "k"}).status_code == 500
        monkeypatch.undo()
        assert _upload(c, headers={"Idempotency-Key": "k"}).status_code == 201


def test_keys_survive_a_restart(catalog):
    with _client(catalog, api_key=None) as c:
        first = _upload(c, headers={"Idempotency-Key": "restart"})
    with _client(catalog, api_key=None) as c:
        replay = _upload(c, headers={"Idempotency-Key": "restart"})
    assert (replay.status_code, replay.content) == (201, first.content)


@pytest.mark.parametrize("key", ["", " x", "x" * 256, "caf\u00e9"])
def test_a_malformed_key_is_422(client, key):
    r = _upload(client, headers={"Idempotency-Key": key.encode()})
    _error(r, 422, "invalid_request",
           "Idempotency-Key must be 1 to 255 printable ASCII characters (a UUID, say), fresh "
           "for each new upload")  # fmt: skip


def test_an_index_written_before_versions_loads_at_version_1(index_dir):
    manifest = json.loads((index_dir / "manifest.json").read_text())
    manifest.pop("seq", None)
    (index_dir / "manifest.json").write_text(json.dumps(manifest))
    for entry in manifest["categories"].values():
        meta_path = index_dir / entry["dir"] / "meta.json"
        meta = json.loads(meta_path.read_text())
        for record in meta["models"]:
            record.pop("version")
        meta_path.write_text(json.dumps(meta))
    with _client(index_dir, api_key=None) as c:
        listed = c.get("/models", params={"limit": 100}).json()["models"]
        assert {m["version"] for m in listed} == {1}
        assert c.get("/models/demo-chair-0000").headers["etag"] == '"chair/demo-chair-0000/1"'
        r = _upload(c, "demo-chair-0000", headers={"If-Match": '"chair/demo-chair-0000/1"'})
        assert r.status_code == 200 and r.json()["version"] == 2
