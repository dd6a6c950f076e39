"""POST /points/decode and GET /demo/scan: the clouds the service hands back (the viewer's data),
and the poses of the alternatives of /register."""

import base64
import io

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.main import create_app
from service.api.points import encode_points
from service.geometry.rigid import rotation_error_deg, to_matrix
from service.pointcloud.readers import read_point_cloud_bytes


@pytest.fixture(scope="module")
def client(settings):
    with TestClient(create_app(settings)) as c:
        yield c


def _array(wire: dict) -> np.ndarray:
    assert wire["dtype"] == "float32"
    raw = base64.b64decode(wire["data"])
    return np.frombuffer(raw, dtype="<f4").reshape(wire["shape"])


def _error(response, status, code, match):
    assert response.status_code == status, response.text
    body = response.json()["error"]
    assert body["type"] == code and match in body["message"], body


def _npy(xyz: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, xyz)
    return buf.getvalue()


def _ply(xyz: np.ndarray) -> bytes:
    header = f"ply\nformat ascii 1.0\nelement vertex {len(xyz)}\n"
    header += "property float x\nproperty float y\nproperty float z\nend_header\n"
    return (header + "\n".join(" ".join(f"{v:.6f}" for v in row) for row in xyz)).encode()


@pytest.mark.parametrize("suffix,write", [(".npy", _npy), (".ply", _ply)])
def test_a_decoded_file_is_the_cloud_register_reads(client, suffix, write):
    xyz = np.random.default_rng(0).uniform(-0.5, 0.5, size=(500, 3)).astype(np.float32)
    data = write(xyz)
    r = client.post("/points/decode", files={"file": ("scan" + suffix, data)})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["n_points"] == 500 and body["source"] == "scan" + suffix
    got = _array(body["points"])
    np.testing.assert_array_equal(got, read_point_cloud_bytes(data, suffix))
    np.testing.assert_allclose(got, xyz, atol=1e-6)


def test_a_decoded_mesh_is_sampled_as_register_samples_it(client, tmp_path):
    from model.shapes import generate, write_obj

    path = tmp_path / "chair.obj"
    write_obj(generate("chair", 1), path)
    data = path.read_bytes()
    body = client.post("/points/decode", files={"file": ("chair.obj", data)}).json()
    np.testing.assert_array_equal(_array(body["points"]), read_point_cloud_bytes(data, ".obj"))


def test_decoding_json_validates_like_register(client):
    xyz = np.random.default_rng(1).normal(size=(100, 3)).astype(np.float32)
    body = client.post("/points/decode", json={"points": encode_points(xyz)}).json()
    assert body["source"] == "json"
    np.testing.assert_array_equal(_array(body["points"]), xyz)
    bad = xyz.copy()
    bad[7, 1] = np.inf
    for path in ("/points/decode", "/register"):
        r = client.post(path, json={"points": encode_points(bad), "category": "chair"})
        _error(r, 422, "invalid_point_cloud", "NaN or infinite")


@pytest.mark.parametrize(
    "name,data,status,code,match",
    [
        (
            "few.xyz",
            b"1 2 3\n4 5 6\n",
            422,
            "invalid_point_cloud",
            "few.xyz has 2 points; at least 32",
        ),
        ("junk.xyz", b"this is not a cloud\n", 422, "unreadable_file", "'this' is not a number"),
        ("cloud.docx", b"PK", 422, "unreadable_file", "unsupported file type '.docx'"),
    ],
)
def test_a_bad_file_gets_the_error_register_gives(client, name, data, status, code, match):
    for path in ("/points/decode", "/register"):
        r = client.post(path, files={"file": (name, data)}, data={"category": "chair"})
        _error(r, status, code, match)
    decode = client.post("/points/decode", files={"file": (name, data)}).json()["error"]
    register = client.post("/register", files={"file": (name, data)}).json()["error"]
    assert decode["message"] == register["message"]


def test_a_demo_scan_is_repeatable_and_its_true_pose_is_recovered(client):
    params = {"category": "chair", "seed": 4}
    scan = client.get("/demo/scan", params=params).json()
    assert scan == client.get("/demo/scan", params=params).json()
    assert scan["category"] == "chair" and scan["partial"] is False and scan["seed"] == 4
    R, p = np.array(scan["R"]), np.array(scan["p"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(scan["T"], to_matrix(R, p), atol=1e-12)
    # The scan is the model's stored points posed by the truth, up to the sensor noise.
    model = client.get(f"/models/{scan['cad_id']}/points", params={"max_points": 100_000}).json()
    cad, query = _array(model["points"]), _array(scan["points"])
    assert len(query) == len(cad)  # every stored point (fewer than n_points)
    back = (query - p) @ R  # R^T (q - p), row-wise
    nearest = np.linalg.norm(back[:, None] - cad[None], axis=2).min(1)
    diag = np.linalg.norm(cad.max(0) - cad.min(0))
    assert np.median(nearest) < 0.02 * diag
    # Registering the scan against its own model finds that pose.
    out = client.post(
        "/register", json={"points": scan["points"], "category": "chair",
                           "cad_id": scan["cad_id"], "seed": 0},
    ).json()  # fmt: skip
    assert out["status"] == "ok", out
    assert rotation_error_deg(np.array(out["R"]), R) < 5.0


def test_a_partial_demo_scan_shows_one_side(client):
    full = client.get("/demo/scan", params={"category": "table", "seed": 2}).json()
    part = client.get("/demo/scan", params={"category": "table", "seed": 2, "partial": True})
    part = part.json()
    assert part["partial"] is True and part["cad_id"] == full["cad_id"]
    assert 0.15 * full["points"]["shape"][0] <= part["points"]["shape"][0]
    assert part["points"]["shape"][0] < 0.9 * full["points"]["shape"][0]


def test_demo_scans_draw_the_category_and_model_from_the_seed(client):
    drawn = {(s["category"], s["cad_id"]) for s in (
        client.get("/demo/scan", params={"seed": seed}).json() for seed in range(8)
    )}  # fmt: skip
    assert {c for c, _ in drawn} == {"chair", "table"} and len(drawn) > 2
    small = client.get("/demo/scan", params={"cad_id": "demo-table-0002", "n_points": 50}).json()
    assert small["category"] == "table" and small["points"]["shape"] == [50, 3]


@pytest.mark.parametrize(
    "params,status,code,match",
    [
        ({"category": "sofa"}, 404, "unknown_category", "'sofa' is not in the index"),
        ({"category": "chair", "cad_id": "demo-table-0002"}, 404, "unknown_model", "chair"),
        ({"cad_id": "nope"}, 404, "unknown_model", "'nope' is not in the index"),
        ({"n_points": 0}, 422, "invalid_request", "n_points"),
        ({"seed": -1}, 422, "invalid_request", "seed"),
    ],
)
def test_a_bad_demo_scan_request_says_why(client, params, status, code, match):
    _error(client.get("/demo/scan", params=params), status, code, match)


def test_alternatives_carry_their_poses(client):
    scan = client.get("/demo/scan", params={"category": "chair", "seed": 5}).json()
    out = client.post(
        "/register", json={"points": scan["points"], "category": "chair", "top_k": 3, "seed": 0}
    ).json()
    assert len(out["alternatives"]) == 2
    for alt in out["alternatives"]:
        if alt["status"] == "failed":
            assert alt["R"] is None and alt["p"] is None and alt["T"] is None
            continue
        R, p = np.array(alt["R"]), np.array(alt["p"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        np.testing.assert_allclose(alt["T"], to_matrix(R, p), atol=1e-12)
        # Its SCD is that of its own pose: posing the model by it reproduces the number.
        model = client.get(f"/models/{alt['cad_id']}/points", params={"max_points": 100_000})
        cad = _array(model.json()["points"]) @ R.T + p
        query = _array(scan["points"])
        scd = np.linalg.norm(query[:, None] - cad[None], axis=2).min(1).mean()
        assert scd == pytest.approx(alt["scd"], rel=0.05)


def test_a_resized_demo_scan_is_the_model_scaled_by_its_true_s(client):
    plain = client.get("/demo/scan", params={"category": "chair", "seed": 6}).json()
    big = client.get("/demo/scan", params={"category": "chair", "seed": 6, "scale": 1.5}).json()
    assert plain["s"] == 1.0 and big["s"] == 1.5 and big["cad_id"] == plain["cad_id"]
    assert big["R"] == plain["R"]
    R, p = np.array(big["R"]), np.array(big["p"])
    np.testing.assert_allclose(np.array(big["T"])[:3, :3], 1.5 * R, atol=1e-12)
    back = (_array(big["points"]) - p) @ R / 1.5  # the model's frame and size
    np.testing.assert_allclose(back, (_array(plain["points"]) - plain["p"]) @ R, atol=1e-5)
    _error(client.get("/demo/scan", params={"scale": 0}), 422, "invalid_request", "scale")
