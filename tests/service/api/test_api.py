import json

import numpy as np
import pytest
from fastapi.testclient import TestClient

from model.shapes import generate
from service.api.main import create_app
from service.geometry.rigid import random_rotation, rotation_error_up_to_symmetry


@pytest.fixture(scope="module")
def client(settings):
    with TestClient(create_app(settings)) as c:
        yield c


def _query(category, seed, n=4000):
    """A resampled, randomly posed copy of demo model `seed`: (points list, shape, R, p)."""
    shape = generate(category, seed)
    rng = np.random.default_rng(seed + 50)
    rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, size=3)
    points = shape.sample(n, seed=seed + 777) @ rot.T + trans
    return points.tolist(), shape, rot, trans


def _error(response, status, code, match):
    assert response.status_code == status, response.text
    body = response.json()
    assert body["error"]["type"] == code
    assert match in body["error"]["message"], body["error"]["message"]


def test_health_reports_the_loaded_catalog(client):
    r = client.get("/health")
    assert r.status_code == 200
    assert r.json()["categories"] == {"chair": 8, "table": 8}
    assert r.json()["extractor"] == "classical-fpfh"
    assert r.json()["extractors"] == {"chair": "classical-fpfh", "table": "classical-fpfh"}


def test_health_names_each_categorys_extractor(per_category_settings):
    with TestClient(create_app(per_category_settings)) as c:
        body = c.get("/health").json()
    assert body["extractors"] == {"chair": "learned-resunet-small", "table": "classical-fpfh"}
    assert body["extractor"] == "classical-fpfh"  # the default, of categories without a model
    assert body["categories"] == {"chair": 4, "table": 4}


@pytest.mark.parametrize("category,seed", [("chair", 3), ("table", 6)])
def test_retrieve_finds_the_model_a_posed_resampled_query_came_from(client, category, seed):
    points, *_ = _query(category, seed)
    r = client.post("/retrieve", json={"category": category, "points": points, "k": 3})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["category"] == category
    assert body["results"][0]["cad_id"] == f"demo-{category}-{seed:04d}"
    assert len(body["results"]) == 3
    distances = [h["distance"] for h in body["results"]]
    assert distances == sorted(distances)
    assert {"encode", "retrieve", "total"} <= set(body["timing_ms"])


@pytest.mark.parametrize("category,seed", [("chair", 2), ("table", 5)])
def test_register_retrieves_and_recovers_the_pose(client, category, seed):
    points, shape, rot, trans = _query(category, seed)
    r = client.post("/register", json={"category": category, "points": points})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "ok" and body["cad_id"] == f"demo-{category}-{seed:04d}"
    est = np.array(body["R"])
    assert rotation_error_up_to_symmetry(est, rot, shape.rotations_about_up()) < 3.0
    assert np.linalg.norm(np.array(body["p"]) - trans) < 0.02
    np.testing.assert_allclose(np.array(body["T"])[:3, :3], est)
    assert body["scd"] < 0.015 and body["retrieval_distance"] is not None
    assert body["symmetry_classes"] == (2 if category == "chair" else 4)


def test_register_a_named_model_with_a_seed_is_repeatable(client):
    points, *_ = _query("chair", 1)
    req = {"category": "chair", "points": points, "cad_id": "demo-chair-0001", "seed": 4}
    a, b = client.post("/register", json=req).json(), client.post("/register", json=req).json()
    assert a["R"] == b["R"] and a["p"] == b["p"] and a["scd"] == b["scd"]
    assert a["retrieval_distance"] is None


def test_symmetry_classes_can_be_overridden_per_request(client):
    points, *_ = _query("table", 2)
    body = {"category": "table", "points": points, "symmetry_classes": 1}
    r = client.post("/register", json=body)
    assert r.status_code == 200 and r.json()["symmetry_classes"] == 1
    assert r.json()["used_symmetry"] is False


GOOD = _query("chair", 0, n=500)[0]

BAD_INPUTS = [
    ({"category": "chair", "points": [[0.0, 1.0]] * 100}, 422, "invalid_point_cloud", "(N, 3)"),
    (
        {"category": "chair", "points": [[0.0, 1.0, 2.0, 3.0]] * 100},
        422,
        "invalid_point_cloud",
        "(N, 3)",
    ),
    (
        {"category": "chair", "points": [[0.0, 1.0, 2.0]] * 50 + [[1.0, 2.0]]},
        422,
        "invalid_point_cloud",
        "rows have different lengths",
    ),
    ({"category": "chair", "points": []}, 422, "invalid_point_cloud", "at least"),
    (
        {"category": "chair", "points": GOOD[:3]},
        422,
        "invalid_point_cloud",
        "at least 32 are needed",
    ),
    (
        {"category": "chair", "points": [[1e30, 0.0, 0.0]] + GOOD[1:]},
        422,
        "invalid_point_cloud",
        "implausible",
    ),
    (
        {"category": "chair", "points": [[0.0, 0.0, 0.0]] * 100},
        422,
        "invalid_point_cloud",
        "voxels",
    ),
    ({"category": "chair", "points": [["a", "b", "c"]] * 40}, 422, "invalid_request", "points"),
    ({"category": "chair", "points": "not a list"}, 422, "invalid_request", "points"),
    ({"category": "chair"}, 422, "invalid_request", "points: Field required"),
    ({"category": "sofa", "points": GOOD}, 404, "unknown_category", "known: chair, table"),
]


@pytest.mark.parametrize("endpoint", ["/retrieve", "/register"])
@pytest.mark.parametrize("body,status,code,match", BAD_INPUTS)
def test_bad_input_is_a_4xx_that_says_what_is_wrong(client, endpoint, body, status, code, match):
    _error(client.post(endpoint, json=body), status, code, match)


@pytest.mark.parametrize(
    "k,match",
    [(0, "k: Input should be greater than or equal to 1"), (1000, "k must be between 1 and 100")],
)
def test_k_out_of_range_is_422(client, k, match):
    body = {"category": "chair", "points": GOOD, "k": k}
    _error(client.post("/retrieve", json=body), 422, "invalid_request", match)


@pytest.mark.parametrize("endpoint", ["/retrieve", "/register"])
def test_nan_and_inf_are_rejected(client, endpoint):
    for bad in (float("nan"), float("inf")):
        # json.dumps writes the NaN / Infinity literals that Python's JSON parser accepts.
        raw = json.dumps({"category": "chair", "points": GOOD[:5] + [[0.0, bad, 0.0]] + GOOD})
        r = client.post(endpoint, content=raw, headers={"content-type": "application/json"})
        _error(r, 422, "invalid_point_cloud", "NaN or infinite values (first at row 5)")


@pytest.mark.parametrize("endpoint", ["/retrieve", "/register"])
def test_too_many_points_is_413(client, endpoint):
    body = {"category": "chair", "points": [[0.0, 0.0, 0.0]] * 20_001}
    _error(client.post(endpoint, json=body), 413, "too_many_points", "the limit is 20000")


def test_unknown_cad_id_is_404(client):
    body = {"category": "chair", "points": GOOD, "cad_id": "no-such-model"}
    _error(client.post("/register", json=body), 404, "unknown_model", "'no-such-model'")


def test_a_table_id_is_not_a_chair(client):
    body = {"category": "chair", "points": GOOD, "cad_id": "demo-table-0001"}
    _error(client.post("/register", json=body), 404, "unknown_model", "not in category 'chair'")


@pytest.mark.parametrize("g", [0, 9])
def test_symmetry_classes_out_of_range_is_422(client, g):
    body = {"category": "chair", "points": GOOD, "symmetry_classes": g}
    _error(client.post("/register", json=body), 422, "invalid_request", "symmetry_classes")


def test_malformed_json_is_422(client):
    r = client.post("/register", content=b"{not json", headers={"content-type": "application/json"})
    _error(r, 422, "invalid_request", "JSON")
