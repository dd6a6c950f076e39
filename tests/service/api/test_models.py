"""The CAD library over HTTP: GET/POST/DELETE /models, on a private copy of the small index in
each store where the store does not matter to the test (`catalog`: a folder, PostgreSQL)."""

import shutil
from pathlib import Path

import numpy as np
import open3d as o3d
import psycopg
import pytest
from fastapi.testclient import TestClient

from index.store import CadIndex
from index.stores import load_catalog
from model.shapes import generate, write_obj
from service.api.main import create_app
from service.api.points import encode_points
from service.geometry.rigid import random_rotation
from service.settings import Settings

KEY = "s3cret-key"


@pytest.fixture
def index_dir(small_index, tmp_path):
    return shutil.copytree(small_index, tmp_path / "index")


def _client(location, **settings) -> TestClient:
    """A client of the catalog at `location` (a folder or a postgresql:// URL)."""
    limits = {"min_points": 32, "max_points": 20_000}
    if str(location).startswith("postgresql://"):
        return TestClient(
            create_app(Settings(catalog={"url": location}, limits=limits, **settings))
        )
    return TestClient(create_app(Settings(index_dir=location, limits=limits, **settings)))


@pytest.fixture
def client(catalog):
    with _client(catalog, api_key=None) as c:
        yield c


def _cloud(category="chair", seed=100, n=3000) -> np.ndarray:
    return generate(category, seed).sample(n, seed=seed)


def _posed_query(category, seed, n=4000) -> list:
    """A resampled, randomly posed copy of generated shape `seed`."""
    rng = np.random.default_rng(seed + 50)
    rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, size=3)
    return (generate(category, seed).sample(n, seed=seed + 777) @ rot.T + trans).tolist()


def _upload(client, cad_id="mine", category="chair", points=None, headers=None, **extra):
    points = _cloud().tolist() if points is None else points
    body = {"cad_id": cad_id, "category": category, "points": points, **extra}
    return client.post("/models", json=body, headers=headers or {})


def _error(response, status, code, match):
    assert response.status_code == status, response.text
    body = response.json()
    assert body["error"]["type"] == code
    assert match in body["error"]["message"], body["error"]["message"]


def _file_part(tmp_path, encoding, category, seed) -> tuple[str, bytes]:
    if encoding == "ply":
        path = tmp_path / "model.ply"
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_cloud(category, seed)))
        assert o3d.io.write_point_cloud(str(path), cloud)
    else:
        path = tmp_path / "model.obj"
        write_obj(generate(category, seed), path)
    return path.name, path.read_bytes()


@pytest.mark.parametrize(
    "encoding,category,seed",
    [
        ("lists", "chair", 100),
        ("base64", "table", 101),
        ("ply", "chair", 102),
        ("obj", "table", 103),
    ],
)
def test_an_uploaded_model_is_retrieved_top1_for_a_posed_resampled_copy(
    client, tmp_path, encoding, category, seed
):
    cad_id = f"mine-{encoding}"
    if encoding in ("lists", "base64"):
        cloud = _cloud(category, seed)
        points = cloud.tolist() if encoding == "lists" else encode_points(cloud)
        r = _upload(client, cad_id, category, points)
    else:
        name, data = _file_part(tmp_path, encoding, category, seed)
        form = {"cad_id": cad_id, "category": category, "symmetry_classes": "4"}
        r = client.post("/models", data=form, files={"file": (name, data)})
    assert r.status_code == 201, r.text
    body = r.json()
    assert (body["cad_id"], body["category"], body["result"]) == (cad_id, category, "created")
    assert body["category_created"] is False and body["n_points"] > 100
    assert body["symmetry_classes"] == (4 if encoding in ("ply", "obj") else None)
    query = {"category": category, "points": _posed_query(category, seed), "k": 3}
    hits = client.post("/retrieve", json=query).json()["results"]
    assert hits[0]["cad_id"] == cad_id


def test_posting_an_existing_cad_id_replaces_it(client):
    first = _upload(client, source="scanner-1")
    assert first.status_code == 201 and first.json()["result"] == "created"
    second = _upload(client, points=_cloud(seed=101).tolist(), symmetry_classes=2)
    assert second.status_code == 200 and second.json()["result"] == "replaced"
    listed = client.get("/models", params={"category": "chair"}).json()
    assert listed["total"] == 9
    got = client.get("/models/mine").json()
    assert got["symmetry_classes"] == 2 and got["source"] == "http-upload"


def test_a_new_category_is_created_and_removed_with_its_last_model(client, catalog):
    r = _upload(client, "s1", "sofa")
    assert r.status_code == 201 and r.json()["category_created"] is True
    assert client.get("/health").json()["categories"] == {"chair": 8, "sofa": 1, "table": 8}
    assert client.delete("/models/s1").status_code == 204
    assert "sofa" not in load_catalog(catalog).categories
    _error(client.get("/models", params={"category": "sofa"}), 404, "unknown_category", "sofa")


def test_delete_then_the_model_is_gone(client):
    r = client.delete("/models/demo-chair-0003", params={"category": "chair"})
    assert r.status_code == 204 and r.content == b""
    _error(client.get("/models/demo-chair-0003"), 404, "unknown_model", "'demo-chair-0003'")
    _error(client.delete("/models/demo-chair-0003"), 404, "unknown_model", "not in the index")
    assert client.get("/models").json()["total"] == 15


def test_paging_covers_every_model_once_in_order(client):
    pages = [client.get("/models", params={"offset": o, "limit": 5}).json() for o in (0, 5, 10, 15)]
    assert [len(p["models"]) for p in pages] == [5, 5, 5, 1]
    assert {p["total"] for p in pages} == {16}
    keys = [(m["category"], m["cad_id"]) for p in pages for m in p["models"]]
    assert keys == sorted(keys) and len(set(keys)) == 16
    first = pages[0]["models"][0]
    assert first == {
        "cad_id": "demo-chair-0000",
        "category": "chair",
        "source": first["source"],
        "n_points": first["n_points"],
        "symmetry_classes": None,
        "version": 1,
    }
    tables = client.get("/models", params={"category": "table", "limit": 3}).json()
    assert tables["total"] == 8 and [m["category"] for m in tables["models"]] == ["table"] * 3
    assert client.get("/models", params={"offset": 99}).json()["models"] == []
    _error(client.get("/models", params={"limit": 0}), 422, "invalid_request", "limit")


def test_a_cad_id_in_two_categories_needs_the_category(client):
    assert _upload(client, "demo-chair-0001", "table").status_code == 201
    msg = "cad_id 'demo-chair-0001' is in several categories (chair, table); pass ?category="
    _error(client.get("/models/demo-chair-0001"), 409, "conflict", msg)
    _error(client.delete("/models/demo-chair-0001"), 409, "conflict", msg)
    r = client.get("/models/demo-chair-0001", params={"category": "table"})
    assert r.status_code == 200 and r.json()["category"] == "table"


def _tree(location):
    """A folder's files and their mtimes; a database's models and changes."""
    if location.startswith("postgresql://"):
        with psycopg.connect(location) as conn:
            return [conn.execute(f"SELECT * FROM {t} ORDER BY 1, 2").fetchall()
                    for t in ("models", "changes")]  # fmt: skip
    folder = Path(location)
    return sorted((str(p.relative_to(folder)), p.stat().st_mtime_ns) for p in folder.rglob("*"))


@pytest.mark.parametrize(
    "field,value",
    [
        ("cad_id", "../x"),
        ("cad_id", "a/b"),
        ("cad_id", ".hidden"),
        ("cad_id", "x" * 200),
        ("cad_id", ""),
        ("category", "../chair"),
        ("category", ".chair"),
    ],
)
def test_unsafe_names_are_422_and_never_reach_the_store(client, catalog, field, value):
    before = _tree(catalog)
    body = {"cad_id": "ok", "category": "chair", field: value}
    r = _upload(client, body["cad_id"], body["category"])
    _error(r, 422, "invalid_request", f"{field} '{value[:40]}")
    assert "is not allowed: use 1 to 128 letters, digits" in r.json()["error"]["message"]
    assert _tree(catalog) == before


@pytest.mark.parametrize("cad_id", [".hidden", "x" * 200])
def test_unsafe_names_in_the_path_are_422(client, cad_id):
    _error(client.delete(f"/models/{cad_id}"), 422, "invalid_request", "is not allowed")


def test_writes_need_the_api_key_when_one_is_set(catalog):
    with _client(catalog, api_key=KEY) as c:
        _error(_upload(c), 401, "unauthorized", "send it in the X-API-Key header")
        _error(_upload(c, headers={"X-API-Key": "wrong"}), 403, "forbidden", "does not match")
        _error(c.delete("/models/demo-chair-0000"), 401, "unauthorized", "X-API-Key")
        assert _upload(c, headers={"X-API-Key": KEY}).status_code == 201
        r = c.delete("/models/mine", headers={"X-API-Key": KEY})
        assert r.status_code == 204
        assert c.get("/models").status_code == 200  # reads stay open
        assert c.get("/models/demo-chair-0000").status_code == 200


def test_reads_need_the_key_when_protected(index_dir):
    with _client(index_dir, api_key=KEY, protect_reads=True) as c:
        _error(c.get("/models"), 401, "unauthorized", "X-API-Key")
        _error(c.get("/models/demo-chair-0000", headers={"X-API-Key": "no"}), 403, "forbidden", "")
        assert c.get("/models", headers={"X-API-Key": KEY}).status_code == 200


def test_a_write_killed_mid_way_leaves_both_indexes_as_they_were(index_dir, monkeypatch):
    def crash(*_):
        raise OSError("disk full")

    limits = {"min_points": 32, "max_points": 20_000}
    app = create_app(Settings(index_dir=index_dir, limits=limits, api_key=None))
    with TestClient(app, raise_server_exceptions=False) as c:
        monkeypatch.setattr("index.store._write_json_atomic", crash)
        _error(_upload(c), 500, "internal_error", "OSError: disk full")
        _error(c.delete("/models/demo-chair-0000"), 500, "internal_error", "disk full")
        monkeypatch.undo()
        assert c.get("/models").json()["total"] == 16  # the in-memory index is unchanged
        _error(c.get("/models/mine"), 404, "unknown_model", "'mine'")
        assert c.get("/models/demo-chair-0000").status_code == 200
    assert {k: len(v) for k, v in CadIndex.load(index_dir).categories.items()} == {
        "chair": 8,
        "table": 8,
    }


def test_the_stored_catalog_is_what_the_api_lists_and_survives_a_restart(client, catalog):
    _upload(client, "mine", symmetry_classes=1)
    _upload(client, "demo-table-0002", "table", _cloud("table", 104).tolist())  # replaces
    _upload(client, "s1", "sofa")
    client.delete("/models/demo-chair-0005")
    listed = client.get("/models", params={"limit": 1000}).json()["models"]
    disk = load_catalog(catalog).categories
    on_disk = [
        {
            "cad_id": i,
            "category": name,
            "source": cat.get(i).source,
            "n_points": len(cat.get(i).xyz),
            "symmetry_classes": cat.get(i).symmetry_classes,
            "version": cat.get(i).version,
        }
        for name, cat in disk.items()
        for i in cat.cad_ids
    ]
    assert listed == sorted(on_disk, key=lambda m: (m["category"], m["cad_id"]))
    with _client(catalog, api_key=None) as restarted:
        assert restarted.get("/models", params={"limit": 1000}).json()["models"] == listed
        query = {"category": "table", "points": _posed_query("table", 104), "k": 1}
        assert restarted.post("/retrieve", json=query).json()["results"][0]["cad_id"] == (
            "demo-table-0002"
        )


def _wire_array(wire: dict) -> np.ndarray:
    import base64

    return np.frombuffer(base64.b64decode(wire["data"]), "<f4").reshape(wire["shape"])


def test_a_models_points_are_its_stored_points_in_query_units(client):
    # A new category of metre-sized models: stored divided by its scale, handed back in metres.
    cloud = 3.0 * _cloud("chair", 104)
    assert _upload(client, "big", "bigchair", cloud.tolist()).status_code == 201
    r = client.get("/models/big/points", params={"max_points": 100_000})
    assert r.status_code == 200, r.text
    body = r.json()
    xyz = _wire_array(body["points"])
    assert (body["cad_id"], body["category"]) == ("big", "bigchair")
    assert body["n_points"] == len(xyz) == client.get("/models/big").json()["n_points"]
    extent = xyz.max(0) - xyz.min(0)
    np.testing.assert_allclose(extent, cloud.max(0) - cloud.min(0), rtol=0.05)
    # Fewer asked: every k-th of the same points, no more than asked.
    few = client.get("/models/big/points", params={"max_points": 100}).json()
    sub = _wire_array(few["points"])
    assert len(sub) <= 100 and few["n_points"] == len(xyz)
    np.testing.assert_array_equal(sub, xyz[:: -(-len(xyz) // 100)])


def test_a_models_points_answer_the_errors_of_the_model(client):
    _error(client.get("/models/nope/points"), 404, "unknown_model", "'nope'")
    _error(client.get("/models/demo-chair-0001/points", params={"max_points": 0}), 422,
           "invalid_request", "max_points")  # fmt: skip
    assert _upload(client, "demo-chair-0001", "sofa").status_code == 201
    _error(client.get("/models/demo-chair-0001/points"), 409, "conflict", "several categories")
    r = client.get("/models/demo-chair-0001/points", params={"category": "sofa"})
    assert r.json()["category"] == "sofa"


def test_a_models_points_need_the_key_where_the_models_do(index_dir):
    with _client(index_dir, api_key=KEY, protect="models") as c:
        _error(c.get("/models/demo-chair-0001/points"), 401, "unauthorized", "X-API-Key")
        ok = c.get("/models/demo-chair-0001/points", headers={"X-API-Key": KEY})
        assert ok.status_code == 200
    with _client(index_dir, api_key=KEY) as c:  # writes only: reads stay open
        assert c.get("/models/demo-chair-0001/points").status_code == 200
