"""The SDK against a real in-process server (conftest.py); every test runs for the sync and the
async client (the `connect` fixture)."""

import asyncio
import base64
import socket
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import open3d as o3d
import pytest
from pydantic import ValidationError

from corsair_client import (
    Alternative,
    APIConnectionError,
    APITimeoutError,
    AsyncCorsairClient,
    BadRequestError,
    ConflictError,
    CorsairClient,
    DecodedPoints,
    DemoScan,
    ForbiddenError,
    Health,
    ModelPoints,
    ModelWritten,
    NotFoundError,
    PayloadTooLargeError,
    RegisterResponse,
    RegistrationStatus,
    RetrieveHit,
    RetrieveResponse,
    UnauthorizedError,
    encode_points,
)
from model.shapes import generate
from service.geometry.rigid import random_rotation

ROT = random_rotation(np.random.default_rng(0))
TRANS = np.array([0.3, 0.0, -0.2])


def _query(category="chair", seed=3, n=3000) -> np.ndarray:
    """A resampled copy of demo-<category>-000<seed>, posed by ROT and TRANS."""
    return generate(category, seed).sample(n, seed=seed + 500) @ ROT.T + TRANS


def _angle_deg(r1, r2) -> float:
    cos = (np.trace(r1.T @ r2) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def _as(form, xyz, tmp_path):
    if form == "array":
        return xyz
    if form == "list":
        return xyz.tolist()
    if form == "open3d":
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    if form == "npy":
        np.save(tmp_path / "q.npy", xyz)
        return tmp_path / "q.npy"
    path = str(tmp_path / "q.ply")
    o3d.io.write_point_cloud(path, o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)))
    return path


def _assert_error(excinfo, status, kind, match):
    err = excinfo.value
    assert (err.status_code, err.type) == (status, kind), err
    assert match in err.message and err.request_id
    assert err.request_id == err.response.headers["x-request-id"]


def test_health_ready_and_version_are_typed(connect, server):
    c = connect(base_url=server.url)
    health = c.health()
    assert isinstance(health, Health) and health.categories == {"chair": 8, "table": 8}
    assert c.ready().status == "ready"
    v = c.version()
    assert v.extractor.name == health.extractor and v.index["chair"].models == 8
    assert health.extractors == {"chair": "classical-fpfh", "table": "classical-fpfh"}
    assert v.extractors["table"].name == health.extractors["table"]


@pytest.mark.parametrize("form", ["array", "list", "open3d", "npy", "ply"])
def test_retrieve_takes_every_form_of_points(connect, server, tmp_path, form):
    c = connect(base_url=server.url)
    out = c.retrieve(_as(form, _query(), tmp_path), "chair", k=3)
    assert isinstance(out, RetrieveResponse) and len(out.results) == 3
    assert out.results[0].cad_id == "demo-chair-0003"
    assert all(h.chamfer is not None and h.chamfer >= 0 for h in out.results)  # re-ranked
    pool = ["demo-chair-0001", "demo-chair-0002"]
    assert {h.cad_id for h in c.retrieve(_query(), "chair", candidates=pool).results} == set(pool)


def test_retrieve_sends_up_as_json_and_in_a_file_upload(connect, server, tmp_path):
    c = connect(base_url=server.url)
    up = ROT @ [0.0, 1.0, 0.0]  # the CAD model's +y in the query frame, a numpy vector
    for points in (_query(), _as("npy", _query(), tmp_path)):
        assert c.retrieve(points, "chair", k=2, up=up).results[0].cad_id == "demo-chair-0003"
    with pytest.raises(BadRequestError, match="up must be 3 finite numbers"):
        c.retrieve(_query(), "chair", up=[0.0, 0.0, 0.0])


def test_register_recovers_the_pose_as_numpy_arrays(connect, server):
    c = connect(base_url=server.url)
    out = c.register(_query(), "chair", top_k=2, seed=0)
    assert isinstance(out, RegisterResponse) and out.cad_id == "demo-chair-0003"
    assert out.status is RegistrationStatus.OK and out.found and out.reason == ""
    assert isinstance(out.R, np.ndarray) and out.R.shape == (3, 3) and out.p.shape == (3,)
    assert _angle_deg(out.R, ROT) < 5 and np.linalg.norm(out.p - TRANS) < 0.03
    np.testing.assert_allclose(out.T[:3, :3], out.R)
    np.testing.assert_allclose(out.T[:3, 3], out.p)
    assert [a.cad_id for a in out.alternatives] != [] and out.model_dump()["R"] == out.R.tolist()
    # Distinct runners-up (none when every pose examined is this one, as on an easy query).
    assert all(
        _angle_deg(h.R, out.R) > 10 and h.scd >= out.scd_before_refine for h in out.other_poses
    )


def test_other_poses_parse_as_numpy_and_are_optional():
    """A server from before `other_poses` answers without the field."""
    body = {
        "category": "chair", "cad_id": "a", "status": "failed", "reason": "no pose", "R": None,
        "p": None, "T": None, "scd": None, "scd_before_refine": None, "refined": False,
        "used_symmetry": False, "symmetry_classes": 2, "retrieval_distance": None,
        "retrieval_margin": None, "n_correspondences": 0, "n_inliers": 0, "inlier_ratio": 0.0,
        "alternatives": [], "warnings": [], "timing_ms": {},
    }  # fmt: skip
    assert RegisterResponse.model_validate(body).other_poses == []
    assert RegisterResponse.model_validate(body).s == 1.0  # from before the scale option too
    rot = np.eye(3)[[1, 0, 2]] * [[1], [1], [-1]]  # a proper rotation
    other = {"R": rot.tolist(), "p": [1.0, 2.0, 3.0], "T": np.eye(4).tolist(), "scd": 0.5}
    (parsed,) = RegisterResponse.model_validate({**body, "other_poses": [other]}).other_poses
    assert isinstance(parsed.R, np.ndarray) and np.array_equal(parsed.R, rot)
    assert parsed.p.tolist() == [1.0, 2.0, 3.0] and parsed.T.shape == (4, 4) and parsed.scd == 0.5
    assert parsed.s == 1.0


def test_register_options_travel_in_a_file_upload(connect, server, tmp_path):
    c = connect(base_url=server.url)
    up = ROT @ [0.0, 1.0, 0.0]  # the CAD model's +y in the query frame
    path = _as("npy", _query(), tmp_path)
    out = c.register(
        path,
        "chair",
        candidates=("demo-chair-0003", "demo-chair-0004"),
        top_k=1,
        seed=1,
        up=up,
        refine=False,
        symmetry_classes=2,
        time_budget_ms=4000,
    )
    assert out.found and out.cad_id == "demo-chair-0003" and out.alternatives == []
    assert out.refined is False and out.symmetry_classes == 2
    np.testing.assert_allclose(out.R @ [0, 1, 0], up, atol=1e-6)  # up is honoured exactly
    assert _angle_deg(out.R, ROT) < 5


def test_register_batch_answers_in_order(connect, server):
    c = connect(base_url=server.url)
    objects = [
        {"points": _query("table", 5), "category": "table", "seed": 0},
        {"points": _query("chair", 2).tolist(), "category": "chair", "cad_id": "demo-chair-0002"},
    ]
    out = c.register_batch(objects)
    assert [r.cad_id for r in out.results] == ["demo-table-0005", "demo-chair-0002"]
    assert all(r.found for r in out.results) and "total" in out.timing_ms
    with pytest.raises(ValueError, match="not file paths"):
        c.register_batch([{"points": "q.npy", "category": "chair"}])


def test_the_cad_library_round_trip(connect, server, kind, tmp_path):
    c = connect(base_url=server.url, api_key=server.api_key)
    cad_id = f"sdk-{kind}-chair"
    np.save(tmp_path / "m.npy", generate("chair", 40).sample(3000, seed=1))
    added = c.add_model(tmp_path / "m.npy", cad_id, "chair", symmetry_classes=4, source="scan")
    assert isinstance(added, ModelWritten)
    assert (added.result, added.category_created, added.symmetry_classes) == ("created", False, 4)
    again = c.add_model(generate("chair", 41).sample(3000, seed=2), cad_id, "chair")
    assert again.result == "replaced" and again.source == "http-upload"
    got = c.get_model(cad_id, category="chair")
    assert (got.cad_id, got.symmetry_classes) == (cad_id, None)
    listed = c.list_models("chair", limit=1000)
    assert cad_id in [m.cad_id for m in listed.models] and listed.total == len(listed.models)
    assert len(c.list_models(offset=1, limit=2).models) == 2
    assert c.delete_model(cad_id, category="chair") is None
    with pytest.raises(NotFoundError) as excinfo:
        c.get_model(cad_id)
    _assert_error(excinfo, 404, "unknown_model", cad_id)


def test_an_ambiguous_cad_id_is_a_conflict(connect, server, kind):
    # max_retries=0: 409 is retried by policy (test_retries.py), which would only slow this down
    c = connect(base_url=server.url, api_key=server.api_key, max_retries=0)
    c.add_model(generate("table", 9).sample(2000), "demo-chair-0001", f"sdk-{kind}-cat")
    with pytest.raises(ConflictError) as excinfo:
        c.get_model("demo-chair-0001")
    _assert_error(excinfo, 409, "conflict", "several categories")
    c.delete_model("demo-chair-0001", category=f"sdk-{kind}-cat")


def test_writes_need_the_right_key(connect, server):
    points = generate("chair", 42).sample(2000)
    with pytest.raises(UnauthorizedError) as excinfo:
        connect(base_url=server.url).add_model(points, "nokey", "chair")
    _assert_error(excinfo, 401, "unauthorized", "X-API-Key")
    with pytest.raises(ForbiddenError) as excinfo:
        connect(base_url=server.url, api_key="wrong").delete_model("demo-chair-0000")
    _assert_error(excinfo, 403, "forbidden", "does not match")


@pytest.mark.parametrize(
    "call,error,status,etype,match",
    [
        (lambda c: c.retrieve(_query()[:5], "chair"), BadRequestError, 422,
         "invalid_point_cloud", "32"),
        (lambda c: c.retrieve([[0, 0, 0], [1, 2]] * 20, "chair"), BadRequestError, 422,
         "invalid_point_cloud", ""),
        (lambda c: c.register(_query(), "chair", top_k=0), BadRequestError, 422,
         "invalid_request", "top_k"),
        (lambda c: c.retrieve(_query(), "sofa"), NotFoundError, 404, "unknown_category", "sofa"),
        (lambda c: c.register(_query(), "chair", cad_id="nope"), NotFoundError, 404,
         "unknown_model", "nope"),
        (lambda c: c.retrieve(np.zeros((20_001, 3)), "chair"), PayloadTooLargeError, 413,
         "too_many_points", "20000"),  # the server's max_points is 20,000
        (lambda c: c.get_model_points("nope"), NotFoundError, 404, "unknown_model", "nope"),
        (lambda c: c.get_model_points("demo-chair-0001", max_points=0), BadRequestError, 422,
         "invalid_request", "max_points"),
        (lambda c: c.demo_scan(category="sofa"), NotFoundError, 404, "unknown_category", "sofa"),
        (lambda c: c.demo_scan(category="chair", cad_id="nope"), NotFoundError, 404,
         "unknown_model", "nope"),
        (lambda c: c.decode_points(_query()[:5]), BadRequestError, 422,
         "invalid_point_cloud", "32"),
        (lambda c: c.decode_points(np.zeros((20_001, 3))), PayloadTooLargeError, 413,
         "too_many_points", "20000"),
        (lambda c: c.register(_query(), "chair", scale_range=(0.5, 2)), BadRequestError, 422,
         "invalid_request", 'scale_range is the prior of scale="estimate"; give both or neither'),
        (lambda c: c.register(_query(), "chair", scale="estimate", scale_range=(2, 1)),
         BadRequestError, 422, "invalid_request", "scale_range must be [lo, hi] with 0 < lo <= hi"),
        (lambda c: c.retrieve(_query(), "chair", scale="estimate", scale_range=(0.1, 5)),
         BadRequestError, 422, "invalid_request", "scale_range spans at most a factor 16"),
        (lambda c: c.retrieve(_query(), "chair", scale="metric"), BadRequestError, 422,
         "invalid_request", "scale: Input should be 'fixed' or 'estimate'"),
        (lambda c: c.demo_scan(category="chair", scale=20), BadRequestError, 422,
         "invalid_request", "scale"),
    ],
)  # fmt: skip
def test_error_answers_raise_typed_exceptions(connect, server, call, error, status, etype, match):
    """The server's own answers: check_limits=False, so the client sends the cloud over
    max_points instead of refusing it (test_limits.py)."""
    with pytest.raises(error) as excinfo:
        call(connect(base_url=server.url, check_limits=False))
    _assert_error(excinfo, status, etype, match)


def test_no_server_is_a_connection_error_and_a_slow_one_a_timeout(connect, server):
    with socket.socket() as s:  # a port bound, never listened on: connections are refused
        s.bind(("127.0.0.1", 0))
        dead_url = f"http://127.0.0.1:{s.getsockname()[1]}"
        with pytest.raises(APIConnectionError) as excinfo:
            connect(base_url=dead_url, max_retries=0).health()
    assert not isinstance(excinfo.value, APITimeoutError)
    with pytest.raises(APITimeoutError):
        connect(base_url=server.url, max_retries=0).register(_query(), "chair", timeout=0.001)


def test_base_url_and_key_come_from_the_environment(connect, server, monkeypatch, kind):
    monkeypatch.setenv("CORSAIR_BASE_URL", server.url)
    monkeypatch.setenv("CORSAIR_API_KEY", server.api_key)
    c = connect()
    assert c.base_url == server.url and server.api_key not in repr(getattr(c, "_client", c))
    assert c.add_model(generate("chair", 43).sample(2000), f"env-{kind}", "chair").cad_id
    c.delete_model(f"env-{kind}")


def test_context_managers_close_their_own_http_client_but_not_an_injected_one(server):
    with CorsairClient(base_url=server.url) as c:
        assert c.health().status == "ok"
    assert c._http.is_closed
    mine = httpx.Client()
    with CorsairClient(base_url=server.url, http_client=mine) as c:
        c.health()
    assert not mine.is_closed
    mine.close()

    async def main():
        async with AsyncCorsairClient(base_url=server.url) as a:
            assert (await a.health()).status == "ok"
        return a._http.is_closed

    assert asyncio.run(main())


def test_the_example_registers_a_generated_chair(server):
    script = Path(__file__).resolve().parents[2] / "clients/python/examples/register_chair.py"
    out = subprocess.run(
        [sys.executable, str(script), "--url", server.url],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("cad_id demo-chair-0007, status ok"), out.stdout
    angle = float(out.stdout.split("true pose: ")[1].split(" degrees")[0])
    assert angle < 5, out.stdout


def test_a_cloud_without_a_category_gets_the_best_fitting_one(connect, server):
    client = connect(base_url=server.url)
    out = client.register(_query("table", seed=2), seed=0)
    assert out.category == "table" and out.category_choice.runner_up == "chair"
    assert 0 < out.category_choice.chamfer < out.category_choice.runner_up_chamfer
    hits = client.retrieve(_query("table", seed=2), k=1)
    assert hits.category == "table" and hits.category_choice == out.category_choice
    assert client.register(_query("chair"), "chair", seed=0).category_choice is None


def _mean_nearest(a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance from each point of a to its nearest point of b."""
    return float(np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1).min(1)).mean())


@pytest.mark.parametrize("partial,seed", [(False, 1), (True, 3)])
def test_a_demo_scan_registers_back_to_its_true_pose(connect, server, partial, seed):
    c = connect(base_url=server.url)
    scan = c.demo_scan(category="chair", partial=partial, seed=seed)
    assert isinstance(scan, DemoScan) and (scan.category, scan.partial) == ("chair", partial)
    assert scan.points.dtype == np.float32 and scan.points.shape[1] == 3 and scan.seed == seed
    assert scan.R.shape == (3, 3) and scan.p.shape == (3,)
    np.testing.assert_allclose(scan.T[:3], np.column_stack([scan.R, scan.p]))
    out = c.register(scan.points, cad_id=scan.cad_id, seed=0)
    assert out.found and out.cad_id == scan.cad_id
    assert _angle_deg(out.R, scan.R) < 5
    again = c.demo_scan(category="chair", partial=partial, seed=seed)
    assert again.cad_id == scan.cad_id and np.array_equal(again.points, scan.points)


SCALE = 1.4


@pytest.mark.parametrize("resize", ["here", "server"])
def test_a_resized_scan_registers_with_its_scale(connect, server, resize):
    """Resized here (the points times SCALE: about the origin, so the true p scales too) or by
    the server (/demo/scan's scale: the model before it is posed, p unchanged)."""
    c = connect(base_url=server.url)
    if resize == "here":
        scan = c.demo_scan(category="chair", seed=1)
        points, true_p = scan.points * SCALE, scan.p * SCALE
    else:
        scan = c.demo_scan(category="chair", seed=1, scale=SCALE)
        assert scan.s == SCALE
        np.testing.assert_allclose(scan.T[:3], np.column_stack([SCALE * scan.R, scan.p]))
        points, true_p = scan.points, scan.p
    out = c.register(points, scale="estimate", cad_id=scan.cad_id, seed=0)
    assert out.found and out.cad_id == scan.cad_id
    assert abs(out.s / SCALE - 1) < 0.1 and _angle_deg(out.R, scan.R) < 10
    np.testing.assert_allclose(out.R.T @ out.R, np.eye(3), atol=1e-9)  # R stays a rotation
    np.testing.assert_allclose(out.T[:3, :3], out.s * out.R)
    np.testing.assert_allclose(out.T[:3, 3], out.p)
    diagonal = np.linalg.norm(np.ptp(points, axis=0))
    assert np.linalg.norm(out.p - true_p) < 0.05 * diagonal
    for other in out.other_poses:
        assert 0.5 <= other.s <= 2 and np.allclose(other.T[:3, :3], other.s * other.R)


def test_the_default_scale_is_fixed_and_changes_nothing(connect, server):
    c = connect(base_url=server.url)
    scan = c.demo_scan(category="chair", seed=1)
    plain = c.register(scan.points, seed=0, top_k=2)
    fixed = c.register(scan.points, seed=0, top_k=2, scale="fixed")
    assert plain.s == 1.0 and np.array_equal(plain.T[:3, :3], plain.R)
    assert [a.s for a in plain.alternatives] == [1.0] and {h.s for h in plain.other_poses} <= {1}
    assert plain.model_dump(exclude={"timing_ms"}) == fixed.model_dump(exclude={"timing_ms"})
    hits = c.retrieve(scan.points, "chair", k=2).results
    assert [h.scale for h in hits] == [None, None]
    assert hits == c.retrieve(scan.points, "chair", k=2, scale="fixed").results


def test_retrieve_estimates_each_hits_scale(connect, server):
    c = connect(base_url=server.url)
    scan = c.demo_scan(category="chair", seed=1)
    out = c.retrieve(scan.points * SCALE, "chair", k=3, scale="estimate", scale_range=(1, 2))
    assert all(1 <= h.scale <= 2 for h in out.results)
    (own,) = [h for h in out.results if h.cad_id == scan.cad_id]
    assert abs(own.scale / SCALE - 1) < 0.1


def test_answers_without_scale_fields_parse_as_unscaled():
    """A server from before the scale option sends no s and no hit scale."""
    hit = RetrieveHit.model_validate({"cad_id": "a", "distance": 0.1})
    assert hit.scale is None
    alt = {"cad_id": "a", "retrieval_distance": 0.1, "status": "failed", "scd": None}
    assert Alternative.model_validate(alt).s == 1.0
    assert Alternative.model_validate({**alt, "s": 1.3}).s == 1.3


def test_a_models_points_are_in_the_frame_a_pose_maps_to_the_query(connect, server):
    c = connect(base_url=server.url)
    cad = c.get_model_points("demo-chair-0003", category="chair")
    assert isinstance(cad, ModelPoints) and cad.cad_id == "demo-chair-0003"
    assert cad.category == "chair"
    assert cad.n_points == c.get_model("demo-chair-0003").n_points
    assert cad.points.shape == (min(cad.n_points, 2048), 3) and cad.points.dtype == np.float32
    few = c.get_model_points("demo-chair-0003", max_points=100)
    assert 50 < len(few.points) <= 100 and few.n_points == cad.n_points
    scan = c.demo_scan(cad_id="demo-chair-0003", seed=2)
    assert scan.category == "chair"  # the category that holds the cad_id
    posed = cad.points @ scan.R.T + scan.p  # scan ≈ R @ cad + p
    diagonal = np.linalg.norm(np.ptp(cad.points, axis=0))
    assert _mean_nearest(scan.points, posed) < 0.02 * diagonal


@pytest.mark.parametrize("form", ["array", "npy", "ply"])
def test_decode_points_is_the_cloud_register_reads(connect, server, tmp_path, form):
    c = connect(base_url=server.url)
    xyz = _query().astype(np.float32)
    out = c.decode_points(_as(form, xyz, tmp_path))
    assert isinstance(out, DecodedPoints) and out.n_points == len(out.points) == len(xyz)
    assert out.source == {"array": "json", "npy": "q.npy", "ply": "q.ply"}[form]
    assert out.points.dtype == np.float32 and out.points.shape == (len(xyz), 3)
    expected = np.load(tmp_path / "q.npy") if form == "npy" else xyz
    np.testing.assert_array_equal(out.points, expected)


def test_each_alternative_carries_its_pose_or_none_when_failed(connect, server):
    out = connect(base_url=server.url).register(_query(), "chair", top_k=4, seed=0)
    assert len(out.alternatives) == 3
    for alt in out.alternatives:
        if alt.status is RegistrationStatus.FAILED:
            assert alt.R is None and alt.p is None and alt.T is None
            continue
        assert isinstance(alt.R, np.ndarray) and alt.R.shape == (3, 3) and alt.p.shape == (3,)
        np.testing.assert_allclose(alt.T[:3], np.column_stack([alt.R, alt.p]))


def test_alternatives_without_a_pose_parse_as_none():
    """A failed alternative sends nulls; a server from before alternatives' poses, nothing."""
    old = {"cad_id": "a", "retrieval_distance": 0.1, "status": "failed", "scd": None}
    assert Alternative.model_validate(old).R is None
    failed = Alternative.model_validate({**old, "R": None, "p": None, "T": None})
    assert (failed.R, failed.p, failed.T) == (None, None, None)


def test_the_wire_form_of_a_cloud_decodes_and_round_trips():
    xyz = np.arange(12, dtype=np.float64).reshape(4, 3) / 7
    body = {"n_points": 4, "source": "json", "points": encode_points(xyz)}
    out = DecodedPoints.model_validate(body)
    assert out.points.dtype == np.float32 and out.points.flags.writeable
    np.testing.assert_array_equal(out.points, xyz.astype(np.float32))
    again = DecodedPoints.model_validate_json(out.model_dump_json())
    np.testing.assert_array_equal(again.points, out.points)
    as64 = {"dtype": "float64", "shape": [4, 3], "data": base64.b64encode(xyz.tobytes()).decode()}
    assert DecodedPoints.model_validate({**body, "points": as64}).points.dtype == np.float32
    for bad, match in [
        ({**as64, "dtype": "int8"}, "float32 or float64"),
        ({**as64, "shape": [5, 3]}, "needs 15"),
        ({**as64, "data": "not base64!"}, "does not decode"),
        ({**as64, "shape": [6, 2]}, r"\(N, 3\)"),
        (xyz.tolist(), "the base64 form"),
    ]:
        with pytest.raises(ValidationError, match=match):
            DecodedPoints.model_validate({**body, "points": bad})
