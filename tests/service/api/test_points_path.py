"""A request's points take one straight path: decoded once in the API layer (service/api/
points.py decode_points; an upload read from its file by parse_body), validated once (as_points,
whose O(N) part is _check_finite), and an upload never re-encoded to base64 on its way to the
pipeline or the library."""

import io
import shutil

import numpy as np
import pytest
from fastapi.testclient import TestClient

from model.shapes import generate
from service.api import points as wire
from service.api.main import create_app
from service.api.points import encode_points
from service.library import CadLibrary
from service.pointcloud import readers, validation
from service.pointcloud.validation import ValidatedPoints
from service.settings import Settings

CLOUD = generate("chair", 3).sample(2000, seed=5).astype(np.float32)


@pytest.fixture(scope="module")
def client(small_index, tmp_path_factory):
    index_dir = shutil.copytree(small_index, tmp_path_factory.mktemp("points-path") / "index")
    limits = {"min_points": 32, "max_points": 20_000}
    with TestClient(create_app(Settings(index_dir=index_dir, limits=limits))) as c:
        yield c


@pytest.fixture
def calls(monkeypatch) -> dict[str, int]:
    """How often each step ran: file parses, base64 decodes and encodes, O(N) validations."""
    seen = {"read": 0, "b64decode": 0, "b64encode": 0, "validate": 0}

    def counting(key, fn):
        def wrapper(*args, **kwargs):
            seen[key] += 1
            return fn(*args, **kwargs)

        return wrapper

    monkeypatch.setattr(readers, "_read_by_suffix", counting("read", readers._read_by_suffix))
    monkeypatch.setattr(validation, "_check_finite", counting("validate", validation._check_finite))
    b64 = wire.base64
    monkeypatch.setattr(b64, "b64decode", counting("b64decode", b64.b64decode))
    monkeypatch.setattr(b64, "b64encode", counting("b64encode", b64.b64encode))
    return seen


def _npy() -> dict:
    buf = io.BytesIO()
    np.save(buf, CLOUD)
    return {"file": ("scan.npy", buf.getvalue(), "application/octet-stream")}


def _register_json(client, points):
    body = {"category": "chair", "points": points, "cad_id": "demo-chair-0003", "seed": 0}
    return client.post("/register", json=body)


def test_a_base64_register_body_is_decoded_once_and_validated_once(client, calls):
    points = encode_points(CLOUD)
    calls.update(dict.fromkeys(calls, 0))  # encode_points above is the caller's, not ours
    r = _register_json(client, points)
    assert r.status_code == 200, r.text
    assert calls == {"read": 0, "b64decode": 1, "b64encode": 0, "validate": 1}


def test_a_register_body_of_lists_is_validated_once(client, calls):
    r = _register_json(client, CLOUD.tolist())
    assert r.status_code == 200, r.text
    assert calls == {"read": 0, "b64decode": 0, "b64encode": 0, "validate": 1}


@pytest.mark.parametrize("endpoint", ["/register", "/retrieve"])
def test_an_upload_is_read_once_validated_once_and_never_base64(client, calls, endpoint):
    named = {"cad_id": "demo-chair-0003"} if endpoint == "/register" else {}
    r = client.post(endpoint, files=_npy(), data={"category": "chair", **named})
    assert r.status_code == 200, r.text
    assert calls == {"read": 1, "b64decode": 0, "b64encode": 0, "validate": 1}


def test_an_uploaded_model_reaches_the_library_as_the_array_read(client, calls, monkeypatch):
    received = []
    add = CadLibrary.add

    def spy(self, cad_id, category, points, *args, **kwargs):
        received.append(points)
        return add(self, cad_id, category, points, *args, **kwargs)

    monkeypatch.setattr(CadLibrary, "add", spy)
    r = client.post("/models", files=_npy(), data={"cad_id": "uploaded", "category": "chair"})
    assert r.status_code == 201, r.text
    assert calls == {"read": 1, "b64decode": 0, "b64encode": 0, "validate": 1}
    (points,) = received
    assert isinstance(points, ValidatedPoints)
    np.testing.assert_array_equal(points.xyz, CLOUD)
