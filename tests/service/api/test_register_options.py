"""The /register and /retrieve options of the service-API issue, through HTTP."""

import io
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient

from model.shapes import generate
from service.api.main import create_app
from service.api.points import encode_points
from service.geometry.rigid import (
    UP,
    random_rotation,
    rotation_about,
    rotation_between,
    rotation_error_up_to_symmetry,
)

STAGES = {"encode", "retrieve", "match", "ransac", "verify", "refine", "total"}


@pytest.fixture(scope="module")
def client(settings):
    with TestClient(create_app(settings)) as c:
        yield c


def _posed(category, seed, n=3000):
    shape = generate(category, seed)
    rng = np.random.default_rng(seed + 5)
    rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, size=3)
    return shape, shape.sample(n, seed=seed + 99) @ rot.T + trans, rot, trans


def _register(client, **body):
    r = client.post("/register", json=body)
    assert r.status_code == 200, r.text
    return r.json()


def test_an_object_unlike_the_category_is_not_a_confident_pose(client):
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(3000, 3))
    sphere = 0.35 * sphere / np.linalg.norm(sphere, axis=1, keepdims=True)
    body = _register(client, category="chair", points=sphere.tolist())
    assert body["status"] in ("low_confidence", "failed")
    assert "SCD" in body["reason"] or "inliers" in body["reason"] or "RANSAC" in body["reason"]


def test_a_good_registration_is_ok_with_every_quality_figure(client):
    _, points, *_ = _posed("chair", 4)
    body = _register(client, category="chair", points=points.tolist(), top_k=1)
    assert body["status"] == "ok" and body["reason"] == ""
    assert set(body["timing_ms"]) >= STAGES
    assert body["n_inliers"] > 12 and 0 < body["inlier_ratio"] <= 1
    assert body["retrieval_margin"] is not None and body["retrieval_margin"] >= 0
    assert np.array(body["T"]).shape == (4, 4) and body["T"][3] == [0, 0, 0, 1]


def test_other_poses_are_distinct_runners_up_with_worse_scds(client):
    _, points, *_ = _posed("table", 6)
    body = _register(client, category="table", points=points.tolist(), top_k=1)
    others = body["other_poses"]
    assert 1 <= len(others) <= 2  # CORSAIR_VERIFY__OTHER_POSES
    seen = [np.array(body["R"])]
    for other in others:
        rot = np.array(other["R"])
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(rot) == pytest.approx(1.0)
        np.testing.assert_allclose(
            other["T"], [[*rot[i], other["p"][i]] for i in range(3)] + [[0, 0, 0, 1]]
        )
        assert other["scd"] >= body["scd_before_refine"] - 1e-9  # the pose had the lowest SCD
        # each at least 10 degrees from the pose and from the ones before it
        assert all(rotation_error_up_to_symmetry(rot, s, [np.eye(3)]) > 10.0 for s in seen)
        seen.append(rot)


def test_top_k_registers_several_models_and_keeps_the_lowest_scd(client):
    _, points, *_ = _posed("chair", 6)
    body = _register(client, category="chair", points=points.tolist(), top_k=3)
    assert body["cad_id"] == "demo-chair-0006"
    assert len(body["alternatives"]) == 2
    assert all(a["scd"] >= body["scd_before_refine"] for a in body["alternatives"])


def test_candidates_restrict_retrieval_to_a_pool(client):
    _, points, *_ = _posed("chair", 6)
    pool = ["demo-chair-0001", "demo-chair-0002"]
    r = client.post(
        "/retrieve", json={"category": "chair", "points": points.tolist(), "candidates": pool}
    )
    assert r.status_code == 200
    assert {h["cad_id"] for h in r.json()["results"]} == set(pool)
    body = _register(client, category="chair", points=points.tolist(), candidates=pool, top_k=2)
    assert body["cad_id"] in pool and body["alternatives"][0]["cad_id"] in pool


def test_unknown_candidates_are_404(client):
    _, points, *_ = _posed("chair", 1)
    body = {
        "category": "chair",
        "points": points.tolist(),
        "candidates": ["demo-chair-0001", "nope"],
    }
    r = client.post("/register", json=body)
    assert r.status_code == 404
    assert r.json()["error"]["message"] == "candidates not in category 'chair': 'nope'"


def test_refine_false_reports_the_ransac_pose(client):
    _, points, *_ = _posed("table", 2)
    body = _register(client, category="table", points=points.tolist(), refine=False, top_k=1)
    assert body["refined"] is False and body["scd"] == body["scd_before_refine"]
    refined = _register(client, category="table", points=points.tolist(), top_k=1)
    assert refined["scd"] <= refined["scd_before_refine"]


def test_up_axis_searches_yaw_only_and_keeps_the_model_upright(client):
    shape = generate("chair", 5)
    rng = np.random.default_rng(3)
    up = np.array([0.2, -0.3, 0.93])
    up /= np.linalg.norm(up)
    rot = rotation_about(up, 2.0) @ rotation_between(UP, up)
    trans = rng.uniform(-0.5, 0.5, size=3)
    points = shape.sample(3000, seed=7) @ rot.T + trans
    body = _register(client, category="chair", points=points.tolist(), up=up.tolist(), top_k=1)
    est = np.array(body["R"])
    np.testing.assert_allclose(est @ UP, up, atol=1e-9)
    assert rotation_error_up_to_symmetry(est, rot, [np.eye(3)]) < 3.0
    assert np.linalg.norm(np.array(body["p"]) - trans) < 0.02


@pytest.mark.parametrize("endpoint", ["/register", "/retrieve"])
@pytest.mark.parametrize("up", [[0, 0, 0], [1, 2], [float("inf"), 0, 0]])
def test_a_bad_up_axis_is_422(client, endpoint, up):
    _, points, *_ = _posed("chair", 1, n=500)
    raw = json.dumps({"category": "chair", "points": points.tolist(), "up": up})  # allows inf
    r = client.post(endpoint, content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["error"]["type"] == "invalid_request"


def test_retrieve_with_up_reranks_upright_and_reports_the_chamfer_distance(client):
    shape = generate("chair", 5)
    up = np.array([0.2, -0.3, 0.93]) / np.linalg.norm([0.2, -0.3, 0.93])
    rot = rotation_about(up, 2.0) @ rotation_between(UP, up)
    points = shape.sample(3000, seed=7) @ rot.T
    body = {"category": "chair", "points": points.tolist(), "k": 3, "up": up.tolist()}
    r = client.post("/retrieve", json=body)
    assert r.status_code == 200, r.text
    hits = r.json()["results"]
    assert hits[0]["cad_id"] == "demo-chair-0005" and hits[0]["chamfer"] < 0.05


def test_base64_points_give_the_same_answer_as_lists(client):
    _, points, *_ = _posed("chair", 3)
    points = points.astype(np.float32)
    a = _register(client, category="chair", points=points.tolist(), seed=1, top_k=1)
    b = _register(client, category="chair", points=encode_points(points), seed=1, top_k=1)
    assert a["R"] == b["R"] and a["p"] == b["p"] and a["cad_id"] == b["cad_id"]


@pytest.mark.parametrize(
    "encoded,match",
    [
        ({"dtype": "float32", "shape": [10, 3], "data": "!!!"}, "not valid base64"),
        ({"dtype": "float32", "shape": [10, 3], "data": "AAAA"}, "holds 3 bytes"),
        ({"dtype": "float32", "shape": [10, 2], "data": "AAAA"}, "shape must be [N, 3]"),
    ],
)
def test_bad_base64_points_are_422(client, encoded, match):
    r = client.post("/retrieve", json={"category": "chair", "points": encoded})
    assert r.status_code == 422 and match in r.json()["error"]["message"]


def test_a_file_upload_works_like_json(client, tmp_path):
    _, points, *_ = _posed("chair", 3)
    buf = io.BytesIO()
    np.save(buf, points.astype(np.float32))
    files = {"file": ("scan.npy", buf.getvalue(), "application/octet-stream")}
    data = {"category": "chair", "seed": "1", "top_k": "1"}
    r = client.post("/register", files=files, data=data)
    assert r.status_code == 200, r.text
    ref = _register(
        client, category="chair", points=points.astype(np.float32).tolist(), seed=1, top_k=1
    )
    assert r.json()["R"] == ref["R"]
    r = client.post("/retrieve", files=files, data={"category": "chair", "k": "2"})
    assert r.status_code == 200 and len(r.json()["results"]) == 2


def test_an_unreadable_upload_is_422(client):
    files = {"file": ("scan.ply", b"ply\ngarbage", "application/octet-stream")}
    r = client.post("/register", files=files, data={"category": "chair"})
    assert r.status_code == 422 and r.json()["error"]["type"] == "unreadable_file"


def test_a_wrong_content_type_is_422(client):
    r = client.post("/register", content=b"x", headers={"content-type": "text/plain"})
    assert r.status_code == 422 and "unsupported content type" in r.json()["error"]["message"]


def test_batch_registers_every_object_in_order(client):
    _, chair, *_ = _posed("chair", 2)
    _, table, *_ = _posed("table", 3)
    objects = [
        {"category": "chair", "points": encode_points(chair), "top_k": 1},
        {"category": "table", "points": encode_points(table), "top_k": 1},
    ]
    r = client.post("/register/batch", json={"objects": objects})
    assert r.status_code == 200, r.text
    results = r.json()["results"]
    assert [x["cad_id"] for x in results] == ["demo-chair-0002", "demo-table-0003"]


def test_one_bad_object_fails_the_batch_and_is_named(client):
    _, chair, *_ = _posed("chair", 2, n=500)
    objects = [
        {"category": "chair", "points": chair.tolist()},
        {"category": "chair", "points": [[0, 0]] * 40},
    ]
    r = client.post("/register/batch", json={"objects": objects})
    assert r.status_code == 422 and r.json()["error"]["message"].startswith("objects[1]: ")


def test_a_query_in_the_wrong_units_gets_a_warning(client):
    shape = generate("chair", 1)
    millimetres = shape.sample(3000, seed=2) * 1000.0
    r = client.post("/retrieve", json={"category": "chair", "points": millimetres.tolist()})
    assert r.status_code == 200
    assert any("same units" in w for w in r.json()["warnings"])


def test_a_tiny_time_budget_stops_early_and_says_so(client):
    _, points, *_ = _posed("table", 4)
    body = _register(client, category="table", points=points.tolist(), time_budget_ms=0.001)
    assert any("time budget" in w for w in body["warnings"])


def test_the_openapi_document_resolves_every_reference(client):
    doc = client.get("/openapi.json").json()
    schemas = doc["components"]["schemas"]
    refs = set()

    def walk(node):
        if isinstance(node, dict):
            if "$ref" in node:
                refs.add(node["$ref"].rsplit("/", 1)[-1])
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(doc)
    assert refs <= set(schemas), refs - set(schemas)
    register = doc["paths"]["/register"]["post"]["requestBody"]["content"]
    assert set(register) == {"application/json", "multipart/form-data"}
    assert "query ≈ R @ cad + p" in schemas["RegisterResponse"]["properties"]["R"]["description"]


def test_register_reports_its_stages_to_metrics(client):
    _, points, *_ = _posed("chair", 1, n=1500)
    _register(client, category="chair", points=points.tolist(), top_k=1)
    metrics = client.get("/metrics").text
    assert 'route="/register",stage="ransac"' in metrics


def test_every_documented_field_has_a_description(client):
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    undocumented = {
        name: [k for k, v in s.get("properties", {}).items() if "description" not in v
               and "$ref" not in v and not any("$ref" in x for x in v.get("anyOf", []))]
        for name, s in schemas.items()
    }  # fmt: skip
    assert {k: v for k, v in undocumented.items() if v} == {}
    assert "HTTPValidationError" not in schemas  # 422s use the one error body


def test_without_a_category_the_best_fitting_one_answers_and_says_so(client):
    _, query, _, _ = _posed("table", 4)
    body = _register(client, points=query.tolist(), seed=0)
    named = _register(client, points=query.tolist(), seed=0, category="table")
    assert body["category"] == "table" and named["category_choice"] is None
    choice = body["category_choice"]
    assert set(choice) == {"chamfer", "runner_up", "runner_up_chamfer"}
    assert choice["runner_up"] == "chair" and 0 < choice["chamfer"] < choice["runner_up_chamfer"]
    assert (body["cad_id"], body["R"], body["p"]) == (named["cad_id"], named["R"], named["p"])
    r = client.post("/retrieve", json={"points": query.tolist(), "k": 2})
    assert r.status_code == 200 and r.json()["category"] == "table"
    assert r.json()["category_choice"] == choice
    batch = client.post("/register/batch", json={"objects": [{"points": query.tolist()}]})
    assert batch.json()["results"][0]["category_choice"] == choice


def test_a_request_without_a_category_that_cannot_be_answered_gets_its_error(client):
    _, query, _, _ = _posed("chair", 2)
    r = client.post("/register", json={"points": query.tolist(), "candidates": ["demo-chair-0002"]})
    assert r.status_code == 422 and r.json()["error"]["type"] == "invalid_request"
    assert r.json()["error"]["message"] == (
        "candidates are cad_ids of one category: give its category too"
    )
    r = client.post("/register", json={"points": query.tolist(), "cad_id": "no-such-model"})
    assert r.status_code == 404 and r.json()["error"]["type"] == "unknown_model"
    assert r.json()["error"]["message"] == "cad_id 'no-such-model' is in no category of the index"
    r = client.post("/register", json={"points": query.tolist(), "cad_id": "demo-chair-0002"})
    assert r.status_code == 200 and r.json()["category"] == "chair"
