"""The "scale" option of /register and /retrieve through HTTP: "fixed" is the rigid answer,
"estimate" recovers the model's size in the query (``query ≈ s * R @ cad + p``)."""

import numpy as np
import pytest
from fastapi.testclient import TestClient

from model.shapes import generate
from service.api.main import create_app
from service.geometry.rigid import random_rotation, rotation_error_deg

SIZE = 1.4


@pytest.fixture(scope="module")
def client(settings):
    with TestClient(create_app(settings)) as c:
        yield c


def _scaled_chair(seed=3, size=SIZE, n=3000):
    rng = np.random.default_rng(seed + 11)
    rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, size=3)
    points = size * generate("chair", seed).sample(n, seed=seed + 99) @ rot.T + trans
    return points, rot, trans


def _post(client, path="/register", **body):
    r = client.post(path, json=body)
    assert r.status_code == 200, r.text
    return r.json()


def test_estimate_recovers_the_size_and_the_pose_of_a_scaled_chair(client):
    points, rot, trans = _scaled_chair()
    body = _post(client, category="chair", cad_id="demo-chair-0003", points=points.tolist(),
                 scale="estimate", seed=0)  # fmt: skip
    assert body["status"] == "ok"
    s, R, p, T = body["s"], np.array(body["R"]), np.array(body["p"]), np.array(body["T"])
    assert abs(s / SIZE - 1) < 0.05
    assert rotation_error_deg(R, rot) < 10
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0  # a pure rotation
    assert (
        np.allclose(T[:3, :3], s * R) and np.allclose(T[:3, 3], p) and T[3].tolist() == [0, 0, 0, 1]
    )
    assert np.linalg.norm(p - trans) < 0.05 * SIZE
    for other in body["other_poses"]:
        assert np.allclose(np.array(other["T"])[:3, :3], other["s"] * np.array(other["R"]))


def test_estimate_without_cad_id_sizes_every_candidate(client):
    points, rot, _ = _scaled_chair(size=0.7)
    body = _post(client, category="chair", points=points.tolist(), scale="estimate", top_k=2,
                 seed=0)  # fmt: skip
    assert body["status"] == "ok" and abs(body["s"] / 0.7 - 1) < 0.1
    for alt in body["alternatives"]:
        assert alt["s"] > 0 and (alt["T"] is None or np.allclose(
            np.array(alt["T"])[:3, :3], alt["s"] * np.array(alt["R"])))  # fmt: skip


def test_fixed_is_the_default_and_the_rigid_answer(client):
    points, *_ = _scaled_chair(size=1.0)
    common = {"category": "chair", "points": points.tolist(), "seed": 3, "top_k": 2}
    default, fixed = _post(client, **common), _post(client, **common, scale="fixed")
    for key in ("cad_id", "R", "p", "T", "scd", "other_poses", "alternatives"):
        assert default[key] == fixed[key]
    assert fixed["s"] == 1.0 and all(o["s"] == 1.0 for o in fixed["other_poses"])
    assert np.allclose(np.array(fixed["T"])[:3, :3], np.array(fixed["R"]))


@pytest.mark.parametrize(
    "extra, match",
    [
        ({"scale": "estimate", "scale_range": [0, 2]}, "0 < lo <= hi"),
        ({"scale": "estimate", "scale_range": [2, 1]}, "0 < lo <= hi"),
        ({"scale": "estimate", "scale_range": [0.01, 10]}, "at most a factor 16"),
        ({"scale": "fixed", "scale_range": [0.5, 2]}, "scale_range is the prior"),
        ({"scale": "estimate", "scale_range": [1.0]}, "scale_range"),
        ({"scale": "guess"}, "scale"),
    ],
)
@pytest.mark.parametrize("path", ["/register", "/retrieve"])
def test_a_bad_scale_option_is_422_with_a_clear_message(client, path, extra, match):
    points, *_ = _scaled_chair(n=300)
    r = client.post(path, json={"category": "chair", "points": points.tolist(), **extra})
    assert r.status_code == 422, r.text
    assert match in r.json()["error"]["message"]


def test_retrieve_with_estimate_reports_each_models_size(client):
    points, *_ = _scaled_chair(seed=5, size=1.6)
    hits = _post(client, "/retrieve", category="chair", points=points.tolist(), k=3,
                 scale="estimate")["results"]  # fmt: skip
    assert hits[0]["cad_id"] == "demo-chair-0005" and abs(hits[0]["scale"] / 1.6 - 1) < 0.1
    fixed = _post(client, "/retrieve", category="chair", points=points.tolist(), k=3)["results"]
    assert all(h["scale"] is None for h in fixed)


def test_estimate_without_a_category_sizes_the_chosen_one(client):
    points, *_ = _scaled_chair(seed=2, size=1.3)
    body = _post(client, points=points.tolist(), scale="estimate", top_k=1, seed=0)
    assert body["category"] == "chair" and abs(body["s"] / 1.3 - 1) < 0.1
