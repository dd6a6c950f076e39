"""The bad-input catalogue, complete for every endpoint that takes points: POST /retrieve,
/register, /register/batch and /models. Each bad input is a 4xx with the one error body, its
type, and a message that says what is wrong. Hostile requests too: JSON nested 100,000 deep,
bodies over the size limit sent by a client that writes the whole body before it reads (urllib,
against a real `corsair serve`), writes from another site's page (CSRF), and requests without
the key under CORSAIR_PROTECT=all.

tests/service/api/test_api.py already runs its BAD_INPUTS (and NaN/inf, too many points) on
/retrieve and /register: here the same list runs on /register/batch and POST /models, and the
rest of the catalogue on all four, less what test_api.py, test_register_options.py and
test_models.py already check on an endpoint (COVERED)."""

import base64
import io
import json
import shutil
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
from fastapi.testclient import TestClient

from bench.drill.server import start_server
from service.api.main import create_app
from service.settings import Settings
from tests.service.api.test_api import BAD_INPUTS, GOOD

ENDPOINTS = ("/retrieve", "/register", "/register/batch", "/models")
UPLOADS = ("/retrieve", "/register", "/models")  # the ones that take a multipart file
MAX_POINTS = 20_000  # the limits of conftest's `settings`
BODY_LIMIT = 20_000
KEY = "bad-input-key"
CAD_ID = "bad-input"  # what POST /models would create, were a bad input accepted
JSON = {"content-type": "application/json"}


def _settings(index_dir, **changes) -> Settings:
    limits = {"min_points": 32, "max_points": MAX_POINTS, **changes.pop("limits", {})}
    return Settings(index_dir=index_dir, reload_interval_s=0, limits=limits, **changes)


@pytest.fixture(scope="module")
def index_dir(small_index, tmp_path_factory):
    return shutil.copytree(small_index, tmp_path_factory.mktemp("bad-inputs") / "index")


@pytest.fixture(scope="module")
def client(index_dir):
    with TestClient(create_app(_settings(index_dir))) as c:
        yield c


def body_for(endpoint: str, obj: dict) -> dict:
    """A /retrieve body ({"category", "points", ...}) as `endpoint` takes it."""
    if endpoint == "/register/batch":
        return {"objects": [obj]}
    if endpoint == "/models":
        return {"cad_id": CAD_ID, **obj}
    return obj


def post(client, endpoint: str, obj: dict, headers=None):
    # json.dumps writes NaN and Infinity literals, which the service's JSON parser reads.
    raw = json.dumps(body_for(endpoint, obj))
    return client.post(endpoint, content=raw, headers={**JSON, **(headers or {})})


def upload(client, endpoint: str, name: str, data: bytes, headers=None):
    form = {"category": "chair"} | ({"cad_id": CAD_ID} if endpoint == "/models" else {})
    files = {"file": (name, data, "application/octet-stream")}
    return client.post(endpoint, files=files, data=form, headers=headers or {})


def _error(response, status: int, code: str, match: str) -> None:
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert error["type"] == code, error
    assert match in error["message"], error["message"]
    assert error["request_id"] == response.headers["X-Request-ID"]


def _exactly(response, status: int, code: str, message: str) -> None:
    """The whole answer: the status and the one error body, word for word."""
    assert response.status_code == status, response.text
    rid = response.headers["X-Request-ID"]
    assert response.json() == {"error": {"type": code, "message": message, "request_id": rid}}


# -- test_api.py's list, on the two endpoints it does not run on -------------------------------

FROM_TEST_API = [
    pytest.param(endpoint, body, status, code, match, id=f"{endpoint}-{i}")
    for endpoint in ("/register/batch", "/models")
    for i, (body, status, code, match) in enumerate(BAD_INPUTS)
    # POST /models creates a category it does not know (the CAD library section of the README)
    if not (endpoint == "/models" and code == "unknown_category")
]


@pytest.mark.parametrize("endpoint,body,status,code,match", FROM_TEST_API)
def test_the_api_catalogue_holds_for_batch_and_models(client, endpoint, body, status, code, match):
    _error(post(client, endpoint, body), status, code, match)


# -- the rest of the catalogue, on every endpoint ----------------------------------------------


def b64(array, dtype="<f4", shape=None) -> dict:
    arr = np.asarray(array, dtype=dtype)
    name = {"<f4": "float32", "<f8": "float64"}[dtype]
    data = base64.b64encode(arr.tobytes()).decode()
    return {"dtype": name, "shape": list(shape or arr.shape), "data": data}


CLOUD = np.asarray(GOOD, dtype=np.float32)  # 500 points of a chair: valid everywhere
TOO_MANY = np.tile(CLOUD, (MAX_POINTS // len(CLOUD) + 1, 1))[: MAX_POINTS + 1]

# (id, points, status, type, what the message must say); the category is "chair".
CATALOGUE = [
    ("1-point", GOOD[:1], 422, "invalid_point_cloud", "has 1 points; at least 32 are needed"),
    ("2-points", GOOD[:2], 422, "invalid_point_cloud", "has 2 points; at least 32 are needed"),
    ("3-points", GOOD[:3], 422, "invalid_point_cloud", "has 3 points; at least 32 are needed"),
    ("empty", [], 422, "invalid_point_cloud", "has 0 points; at least 32 are needed"),
    ("nan", GOOD[:5] + [[0.0, float("nan"), 0.0]] + GOOD, 422, "invalid_point_cloud",
     "NaN or infinite values (first at row 5)"),
    ("inf", GOOD[:7] + [[float("-inf"), 0.0, 0.0]] + GOOD, 422, "invalid_point_cloud",
     "NaN or infinite values (first at row 7)"),
    ("n-x-2", [p[:2] for p in GOOD], 422, "invalid_point_cloud", "must be an (N, 3) array"),
    ("n-x-4", [[*p, 1.0] for p in GOOD], 422, "invalid_point_cloud", "must be an (N, 3) array"),
    ("ragged", GOOD[:40] + [[1.0, 2.0]], 422, "invalid_point_cloud", "rows have different lengths"),
    ("strings", [["a", "b", "c"]] * 40, 422, "invalid_request", "points"),
    ("numeric-strings", [[str(v) for v in p] for p in GOOD], 422, "invalid_request",
     "Input should be a valid number"),
    ("booleans", [[True, False, True]] * 40, 422, "invalid_request",
     "Input should be a valid number"),
    ("nulls", [[None, 0.0, 0.0]] + GOOD, 422, "invalid_request", "Input should be a valid number"),
    ("1e30", [[1e30, 0.0, 0.0]] + GOOD[1:], 422, "invalid_point_cloud",
     "coordinates up to 1e+30 are implausible"),
    ("1e30-base64", b64([[0.0, 0.0, 1e30]] + GOOD), 422, "invalid_point_cloud",
     "coordinates up to 1e+30 are implausible"),
    ("nan-base64", b64(GOOD[:3] + [[np.nan, 0, 0]] + GOOD, "<f8"), 422, "invalid_point_cloud",
     "NaN or infinite values (first at row 3)"),
    ("too-many-lists", TOO_MANY.tolist(), 413, "too_many_points", "the limit is 20000"),
    ("too-many-base64", b64(TOO_MANY), 413, "too_many_points",
     "has 20001 points; the limit is 20000"),
    ("too-many-claimed", {**b64(CLOUD), "shape": [10**12, 3]}, 413, "too_many_points",
     "the limit is 20000"),
    ("base64-undecodable", {**b64(CLOUD), "data": "!!not base64!!"}, 422, "invalid_point_cloud",
     "not valid base64"),
    ("base64-short", {**b64(CLOUD), "shape": [501, 3]}, 422, "invalid_point_cloud",
     "points data holds 6000 bytes; shape [501, 3] of float32 needs 6012"),
    ("base64-long", {**b64(CLOUD), "shape": [499, 3]}, 422, "invalid_point_cloud",
     "holds 6000 bytes; shape [499, 3] of float32 needs 5988"),
    ("base64-n-x-2", {**b64(CLOUD), "shape": [750, 2]}, 422, "invalid_point_cloud",
     "shape must be [N, 3]; got [750, 2]"),
    ("base64-negative", {**b64(CLOUD), "shape": [-500, 3]}, 422, "invalid_point_cloud",
     "shape must be [N, 3]; got [-500, 3]"),
    ("base64-dtype", {**b64(CLOUD), "dtype": "int8"}, 422, "invalid_request", "dtype"),
]  # fmt: skip
# What an endpoint's own tests already check (test_api.py; base64 on /retrieve:
# test_register_options.py).
COVERED = (
    {("/retrieve", case) for case in ("3-points", "empty", "nan", "inf", "n-x-2", "n-x-4")}
    | {("/register", case) for case in ("3-points", "empty", "nan", "inf", "n-x-2", "n-x-4")}
    | {
        (endpoint, case)
        for endpoint in ("/retrieve", "/register")
        for case in ("ragged", "strings", "1e30", "too-many-lists")
    }
    | {("/retrieve", "base64-undecodable"), ("/retrieve", "base64-short")}
)


def _cases(catalogue, endpoints=ENDPOINTS):
    return [
        pytest.param(endpoint, *rest, id=f"{endpoint}-{name}")
        for name, *rest in catalogue
        for endpoint in endpoints
        if (endpoint, name) not in COVERED
    ]


@pytest.mark.parametrize("endpoint,points,status,code,match", _cases(CATALOGUE))
def test_a_bad_cloud_is_a_4xx_that_says_what_is_wrong(
    client, endpoint, points, status, code, match
):
    r = post(client, endpoint, {"category": "chair", "points": points})
    _error(r, status, code, match)


def test_a_batch_names_the_object_at_fault(client):
    objects = [{"category": "chair", "points": GOOD}, {"category": "chair", "points": []}]
    r = client.post("/register/batch", json={"objects": objects})
    _error(r, 422, "invalid_point_cloud", "objects[1]: points has 0 points")


def test_a_cloud_at_one_spot_is_422_also_for_a_new_category(client):
    """A new category takes its scale from its first model: one with no extent has none."""
    r = post(client, "/models", {"category": "new-category", "points": [[0.5, 0.5, 0.5]] * 100})
    _error(r, 422, "invalid_point_cloud", "no extent (every point at one spot)")


def test_an_up_axis_of_huge_numbers_is_still_a_direction(client):
    """[1e308, 1e308, 0] is the direction [1, 1, 0]; its norm overflows float64."""
    answers = [
        post(client, "/register", {"category": "chair", "points": GOOD, "top_k": 1, "seed": 0,
                                   "up": up}).json()
        for up in ([1e308, 1e308, 0.0], [1.0, 1.0, 0.0])
    ]  # fmt: skip
    assert answers[0]["R"] is not None and answers[0]["R"] == answers[1]["R"], answers[0]


# -- unknown names ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "endpoint,obj,code,match",
    [
        ("/register/batch", {"category": "sofa"}, "unknown_category", "known: chair, table"),
        ("/register/batch", {"cad_id": "nope"}, "unknown_model", "cad_id 'nope' is not in"),
        ("/register/batch", {"cad_id": "demo-table-0001"}, "unknown_model", "category 'chair'"),
        ("/retrieve", {"candidates": ["nope"]}, "unknown_model", "candidates not in category"),
        ("/register/batch", {"candidates": ["demo-chair-0001", "nope"]}, "unknown_model", "'nope'"),
    ],
)
def test_unknown_names_are_404(client, endpoint, obj, code, match):
    r = post(client, endpoint, {"category": "chair", "points": GOOD, **obj})
    _error(r, 404, code, match)


@pytest.mark.parametrize(
    "method,path,code,match",
    [
        ("GET", "/models?category=sofa", "unknown_category", "category 'sofa' is not in the index"),
        ("GET", "/models/nope", "unknown_model", "cad_id 'nope' is not in the index"),
        ("DELETE", "/models/nope", "unknown_model", "cad_id 'nope' is not in the index"),
        ("DELETE", "/models/demo-chair-0001?category=table", "unknown_model", "category 'table'"),
    ],
)
def test_unknown_models_and_categories_in_the_library_are_404(client, method, path, code, match):
    _error(client.request(method, path), 404, code, match)


# -- uploaded files -----------------------------------------------------------------------------


def ply(points, fmt="binary_little_endian") -> bytes:
    header = (
        f"ply\nformat {fmt} 1.0\nelement vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n"
    ).encode()
    if fmt == "ascii":
        return header + "".join(f"{x} {y} {z}\n" for x, y, z in points).encode()
    return header + np.asarray(points, dtype="<f4").tobytes()


def pcd(points, data="ascii") -> bytes:
    n = len(points)
    header = (
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode()
    if data == "ascii":
        return header + "".join(f"{x} {y} {z}\n" for x, y, z in points).encode()
    return header + np.asarray(points, dtype="<f4").tobytes()


def npy(array) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=True)
    return buf.getvalue()


def cut(data: bytes, keep: float = 0.6) -> bytes:
    return data[: int(len(data) * keep)]


FILES = {  # name: the whole, valid file
    "scan.ply": ply(GOOD),
    "ascii.ply": ply(GOOD, "ascii"),
    "scan.pcd": pcd(GOOD, "binary"),
    "ascii.pcd": pcd(GOOD),
    "scan.npy": npy(CLOUD),
}
UNREADABLE = "unreadable_file"
BAD_FILES = [  # (id, file name, content, type, what the message must say)
    ("ply-garbage", "scan.ply", b"ply\ngarbage", UNREADABLE, "not a PLY file"),
    ("ply-truncated", "scan.ply", cut(FILES["scan.ply"]), UNREADABLE, "file is truncated"),
    ("ply-ascii-truncated", "scan.ply", cut(FILES["ascii.ply"]), UNREADABLE, "file is truncated"),
    ("ply-bad-header", "scan.ply", b"ply\nformat ascii 1.0\nelement vertex many\nend_header\n",
     UNREADABLE, "malformed PLY header line 'element vertex many'"),
    ("pcd-garbage", "scan.pcd", b"not a point cloud\n", UNREADABLE, "no DATA line"),
    ("pcd-truncated", "scan.pcd", cut(FILES["scan.pcd"]), UNREADABLE, "file is truncated"),
    ("pcd-ascii-truncated", "scan.pcd", cut(FILES["ascii.pcd"]), UNREADABLE, "file is truncated"),
    ("npy-garbage", "scan.npy", b"not numpy at all", UNREADABLE, "not a valid .npy file"),
    ("npy-truncated", "scan.npy", cut(FILES["scan.npy"]), UNREADABLE, "truncated or corrupt"),
    ("npy-pickle", "scan.npy", npy(np.array([{"x": 1}], dtype=object)), UNREADABLE,
     "Object arrays cannot be loaded"),
    ("npy-n-x-2", "scan.npy", npy(CLOUD[:, :2]), "invalid_point_cloud", "must be an (N, 3) array"),
    ("npy-nan", "scan.npy", npy(np.r_[CLOUD, [[np.nan, 0, 0]]]), "invalid_point_cloud",
     "NaN or infinite values (first at row 500)"),
    ("empty-file", "scan.npy", b"", UNREADABLE, "scan.npy is empty"),
    ("unsupported-suffix", "scan.txt", b"1 2 3\n", UNREADABLE, "unsupported file type '.txt'"),
]  # fmt: skip


@pytest.mark.parametrize("name", sorted(FILES))
def test_the_whole_files_are_read(client, name):
    """The control: each file cut short below is read when whole."""
    r = upload(client, "/retrieve", name, FILES[name])
    assert r.status_code == 200, r.text


@pytest.mark.parametrize(
    "endpoint,name,data,code,match",
    [
        pytest.param(endpoint, name, data, code, match, id=f"{endpoint}-{case}")
        for case, name, data, code, match in BAD_FILES
        for endpoint in UPLOADS
    ],
)
def test_a_bad_upload_is_422_that_says_what_is_wrong(client, endpoint, name, data, code, match):
    _error(upload(client, endpoint, name, data), 422, code, match)


def test_a_batch_takes_no_upload(client):
    r = client.post("/register/batch", files={"file": ("scan.npy", FILES["scan.npy"])})
    _error(r, 422, "invalid_request", "unsupported content type 'multipart/form-data")


# -- the body itself: content type, encoding, size ------------------------------------------


def _valid(endpoint: str) -> bytes:
    return json.dumps(body_for(endpoint, {"category": "chair", "points": GOOD})).encode()


BAD_BODIES = [  # (id, content type, body or None for a valid JSON body, what the message says)
    ("text-plain", "text/plain", None, "unsupported content type 'text/plain'"),
    ("xml", "application/xml", b"<points/>", "unsupported content type 'application/xml'"),
    ("form", "application/x-www-form-urlencoded", b"category=chair", "unsupported content type"),
    ("malformed-json", "application/json", b'{"category": "chair", "points": [[', "not valid JSON"),
    ("not-utf8", "application/json", b'{"category": "\xff\xfe"}', "JSON"),
    ("json-array", "application/json", b"[1, 2, 3]", "body"),
    ("no-boundary", "multipart/form-data", b"--x\r\n", "Missing boundary in multipart"),
    ("bad-multipart", "multipart/form-data; boundary=xyz", b"garbage", "Invalid multipart data"),
]
BODY_COVERED = {("/register", "text-plain"), ("/register", "malformed-json")}


@pytest.mark.parametrize(
    "endpoint,content_type,raw,match",
    [
        pytest.param(endpoint, ct, raw, match, id=f"{endpoint}-{case}")
        for case, ct, raw, match in BAD_BODIES
        for endpoint in ENDPOINTS
        if (endpoint, case) not in BODY_COVERED
        # a batch is JSON only: the multipart cases are its wrong content type
        and not (endpoint == "/register/batch" and ct.startswith("multipart"))
    ],
)
def test_a_bad_body_is_422_that_says_what_is_wrong(client, endpoint, content_type, raw, match):
    raw = _valid(endpoint) if raw is None else raw
    r = client.post(endpoint, content=raw, headers={"content-type": content_type})
    _error(r, 422, "invalid_request", match)


@pytest.fixture(scope="module")
def small_body_client(index_dir):
    with TestClient(create_app(_settings(index_dir, limits={"max_body_bytes": BODY_LIMIT}))) as c:
        yield c


@pytest.mark.parametrize("endpoint", ENDPOINTS)
def test_a_body_over_the_size_limit_is_413(small_body_client, endpoint):
    raw = _valid(endpoint)
    assert len(raw) > BODY_LIMIT
    r = small_body_client.post(endpoint, content=raw, headers=JSON)
    _error(r, 413, "payload_too_large", "larger than the limit of 20,000 bytes")


@pytest.mark.parametrize("endpoint", UPLOADS)
def test_an_upload_over_the_size_limit_is_413(small_body_client, endpoint):
    _error(
        upload(small_body_client, endpoint, "scan.ply", ply(GOOD, "ascii") * 3),
        413,
        "payload_too_large",
        "limit of 20,000 bytes",
    )


# -- JSON nested deeper than any body needs ------------------------------------------------------


def _nested(depth: int, inner: str = "1") -> str:
    return "[" * depth + inner + "]" * depth


def _deep_message(depth: int, where: str = "body") -> str:
    return f"{where} nests JSON arrays and objects {depth} levels deep; at most 32 are allowed"


DEEP_BODIES = [  # (id, body, its depth)
    ("100000-arrays", _nested(100_000, ""), 100_000),  # json.loads: RecursionError, was a 500
    ("100000-objects", '{"a": ' * 100_000 + "1" + "}" * 100_000, 100_000),
    ("deep-points", '{"category": "chair", "points": ' + _nested(40) + "}", 41),
    ("33-levels", json.dumps({"category": "chair", "points": GOOD})[:-1]
     + ', "extra": ' + _nested(32) + "}", 33),
]  # fmt: skip


@pytest.mark.parametrize(
    "endpoint,raw,depth",
    [
        pytest.param(endpoint, raw, depth, id=f"{endpoint}-{case}")
        for case, raw, depth in DEEP_BODIES
        for endpoint in ENDPOINTS
    ],
)
def test_json_nested_too_deep_is_422_on_every_json_endpoint(client, endpoint, raw, depth):
    if endpoint == "/register/batch" and raw.startswith("{"):
        raw = '{"objects": [' + raw + "]}"
        depth += 2
    _exactly(post_raw(client, endpoint, raw), 422, "invalid_request", _deep_message(depth))


def post_raw(client, endpoint: str, raw: str):
    return client.post(endpoint, content=raw.encode(), headers=JSON)


def test_32_levels_are_still_taken(client):
    """The bound's other side: an ignored field 31 arrays deep in the object is depth 32."""
    body = json.dumps({"category": "chair", "points": GOOD})[:-1] + ', "x": ' + _nested(31) + "}"
    assert post_raw(client, "/retrieve", body).status_code == 200


@pytest.mark.parametrize(
    "endpoint,field",
    [(endpoint, field) for endpoint in UPLOADS for field in ("up", "candidates")],
)
def test_a_form_field_of_json_nested_too_deep_is_422(client, endpoint, field):
    form = {"category": "chair", field: _nested(100_000, "")}
    form |= {"cad_id": CAD_ID} if endpoint == "/models" else {}
    files = {"file": ("scan.ply", FILES["scan.ply"], "application/octet-stream")}
    r = client.post(endpoint, files=files, data=form)
    _exactly(r, 422, "invalid_request", _deep_message(100_000, f"form field {field!r}"))


# -- over the size limit, to a client that writes its whole body before it reads ---------------

REAL_BODY_LIMIT = 2**20  # 1 MiB
OVERSIZED = 8 * 2**20


@pytest.fixture(scope="module")
def real_server(index_dir, tmp_path_factory):
    """`corsair serve` on a loopback port: body limit 1 MiB, the API key on writes."""
    log = tmp_path_factory.mktemp("real-server") / "serve.log"
    server = start_server(index_dir, log, limits__max_body_bytes=REAL_BODY_LIMIT, api_key=KEY)
    yield server
    server.stop()


def _urllib(url: str, data, content_type: str = "application/json", headers=None):
    """POST with urllib, which sends `Connection: close` and reads only once the whole body is
    written: (status, body with request_id checked, seconds). A body iterator is sent chunked."""
    request = urllib.request.Request(url, data=data, method="POST")
    request.add_header("Content-Type", content_type)
    for name, value in (headers or {}).items():
        request.add_header(name, value)
    start = time.perf_counter()
    try:
        with urllib.request.urlopen(request, timeout=30) as answer:
            status, body, rid = answer.status, answer.read(), answer.headers["X-Request-ID"]
    except urllib.error.HTTPError as exc:
        status, body, rid = exc.code, exc.read(), exc.headers["X-Request-ID"]
    answer = json.loads(body)
    assert answer.get("error", {}).get("request_id", rid) == rid
    return status, answer, time.perf_counter() - start


def _multipart(size: int) -> tuple[bytes, str]:
    boundary = "corsair-test-boundary"
    head = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"category\"\r\n\r\nchair\r\n"
            f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"scan.ply\""
            "\r\nContent-Type: application/octet-stream\r\n\r\n").encode()  # fmt: skip
    tail = f"\r\n--{boundary}--\r\n".encode()
    return head + b"x" * (
        size - len(head) - len(tail)
    ) + tail, f"multipart/form-data; boundary={boundary}"


def _chunks(size: int, chunk: int = 2**16):
    for _ in range(size // chunk):
        yield b" " * chunk


TOO_LARGE = f"the request body is larger than the limit of {REAL_BODY_LIMIT:,} bytes"


@pytest.mark.slow
@pytest.mark.parametrize(
    "endpoint,form",
    [(endpoint, "json") for endpoint in ENDPOINTS]
    + [(endpoint, "upload") for endpoint in UPLOADS]
    + [(endpoint, "chunked") for endpoint in ENDPOINTS],
)
def test_a_body_over_the_limit_gets_its_413_also_when_the_client_writes_it_all_first(
    real_server, endpoint, form
):
    """The 413 goes out at once (from Content-Length, or when a chunked body passes the limit);
    the server then reads and discards the rest before it closes (the lingering close). Closing
    with the body unread made the kernel reset the connection, and urllib saw "connection reset
    by peer" instead of the 413."""
    if form == "upload":
        data, content_type = _multipart(OVERSIZED)
    else:
        data = _chunks(OVERSIZED) if form == "chunked" else b" " * OVERSIZED
        content_type = "application/json"
    key = {"X-API-Key": KEY}  # a chunked write's key is checked before its body is read
    status, body, seconds = _urllib(real_server.url + endpoint, data, content_type, key)
    assert status == 413, body
    assert body == {"error": {"type": "payload_too_large", "message": TOO_LARGE,
                              "request_id": body["error"]["request_id"]}}  # fmt: skip
    assert seconds < 5, seconds  # the discarding ends with the body, not at its time cap


@pytest.mark.slow
def test_a_write_refused_before_its_body_is_read_gets_its_answer(real_server):
    """A 401 (no key) is sent before the body is read, too: the same lingering close (chunked,
    so that no Content-Length gets the 413 in first)."""
    status, body, _ = _urllib(real_server.url + "/models", _chunks(OVERSIZED))
    assert (status, body["error"]["type"]) == (401, "unauthorized"), body
    assert body["error"]["message"] == (
        "this operation needs an API key: send it in the X-API-Key header"
    )


# -- writes from another site's page (CSRF) ---------------------------------------------------

OWN = "http://testserver"  # the TestClient's Host


def _writes(client, headers: dict) -> dict:
    """Every state-changing operation, as a browser's page could send it without a preflight
    (JSON bodies too: text/plain would be the simple form, and is refused after the guard)."""
    files = {"file": ("scan.ply", FILES["scan.ply"], "application/octet-stream")}
    form = {"category": "chair", "cad_id": CAD_ID}
    obj = {"category": "chair", "points": GOOD}
    out = {endpoint: post(client, endpoint, obj, headers=headers) for endpoint in ENDPOINTS}
    out["/models multipart"] = client.post("/models", files=files, data=form, headers=headers)
    out["DELETE /models"] = client.delete(f"/models/{CAD_ID}", headers=headers)
    return out


CROSS_SITE = [  # (id, headers, message after "cross-site <METHOD> refused: ")
    ("other-origin", {"Origin": "https://evil.example"},
     f"Origin 'https://evil.example' is neither this service's own ({OWN}) nor in "
     "CORSAIR_ALLOWED_ORIGINS"),
    ("other-port", {"Origin": "http://testserver:8080"},
     f"Origin 'http://testserver:8080' is neither this service's own ({OWN}) nor in "
     "CORSAIR_ALLOWED_ORIGINS"),
    ("other-scheme", {"Origin": "https://testserver"},
     f"Origin 'https://testserver' is neither this service's own ({OWN}) nor in "
     "CORSAIR_ALLOWED_ORIGINS"),
    ("null-origin", {"Origin": "null"},
     f"Origin 'null' is neither this service's own ({OWN}) nor in CORSAIR_ALLOWED_ORIGINS"),
    ("sec-fetch-site", {"Sec-Fetch-Site": "cross-site"},
     "it comes from a page of another site (Sec-Fetch-Site: cross-site)"),
]  # fmt: skip


@pytest.mark.parametrize(
    "headers,reason", [c[1:] for c in CROSS_SITE], ids=[c[0] for c in CROSS_SITE]
)
def test_a_write_from_another_site_is_403_before_anything_else(client, headers, reason):
    for name, r in _writes(client, headers).items():
        method = "DELETE" if name.startswith("DELETE") else "POST"
        _exactly(r, 403, "cross_site_request", f"cross-site {method} refused: {reason}")


@pytest.mark.parametrize(
    "headers",
    [{}, {"Origin": OWN}, {"Origin": "HTTP://TESTSERVER:80"}, {"Sec-Fetch-Site": "same-origin"},
     {"Origin": OWN, "Sec-Fetch-Site": "same-origin"}],
    ids=["no-origin", "same-origin", "same-origin-spelt-otherwise", "sec-fetch", "both"],
)  # fmt: skip
def test_writes_from_the_service_itself_and_from_no_browser_pass_the_guard(client, headers):
    """curl and the SDK send no Origin; the service's own pages (/docs) send their own."""
    answers = _writes(client, headers)
    assert answers["/retrieve"].status_code == 200, answers["/retrieve"].text
    assert answers["/register/batch"].status_code == 200
    assert answers["/models"].status_code in (200, 201)
    assert answers["DELETE /models"].status_code == 204


def test_reads_from_another_site_are_not_refused(client):
    """A read changes nothing; without CORS headers the page cannot read the answer."""
    r = client.get("/models", headers={"Origin": "https://evil.example"})
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers


# -- the API key on writes ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def keyed_client(index_dir):
    with TestClient(create_app(_settings(index_dir, api_key=KEY))) as c:
        yield c


@pytest.mark.parametrize(
    "request_kind",
    ["json", "upload", "bad-body", "empty-header", "delete-unknown"],
)
def test_a_write_without_the_api_key_is_401_before_its_body_is_read(keyed_client, request_kind):
    """test_models.py checks a JSON upload and a delete without the key; here the other writes,
    and that the key is checked before anything else, so an unauthenticated caller learns
    nothing about models or bodies."""
    c = keyed_client
    if request_kind == "json":
        r = post(c, "/models", {"category": "chair", "points": GOOD})
    elif request_kind == "upload":
        r = upload(c, "/models", "scan.ply", FILES["scan.ply"])
    elif request_kind == "bad-body":
        r = c.post("/models", content=b"{not json", headers=JSON)
    elif request_kind == "empty-header":
        r = post(c, "/models", {"category": "chair", "points": GOOD}, headers={"X-API-Key": ""})
    else:
        r = c.delete("/models/nope")
    _error(r, 401, "unauthorized", "this operation needs an API key: send it in the X-API-Key")


# -- every endpoint but /health and /ready under CORSAIR_PROTECT=all --------------------------

PROTECTED = [
    ("POST", "/retrieve"), ("POST", "/register"), ("POST", "/register/batch"),
    ("GET", "/models"), ("GET", "/models/demo-chair-0001"), ("POST", "/models"),
    ("DELETE", "/models/demo-chair-0001"), ("GET", "/version"), ("GET", "/metrics"),
    ("GET", "/docs"), ("GET", "/docs/oauth2-redirect"), ("GET", "/redoc"), ("GET", "/openapi.json"),
]  # fmt: skip
NEEDS_KEY = "this operation needs an API key: send it in the X-API-Key header"
WRONG_KEY = "the X-API-Key header does not match the configured API key"


@pytest.fixture(scope="module")
def protected_client(index_dir):
    with TestClient(create_app(_settings(index_dir, api_key=KEY, protect="all"))) as c:
        yield c


@pytest.mark.parametrize("method,path", PROTECTED, ids=[f"{m} {p}" for m, p in PROTECTED])
def test_protect_all_puts_the_key_on_every_endpoint_but_health_and_ready(
    protected_client, method, path
):
    c = protected_client
    _exactly(c.request(method, path), 401, "unauthorized", NEEDS_KEY)
    _exactly(c.request(method, path, headers={"X-API-Key": "x"}), 403, "forbidden", WRONG_KEY)


def test_protect_all_leaves_health_and_ready_open_and_takes_the_key(protected_client):
    c = protected_client
    assert c.get("/health").status_code == 200 and c.get("/ready").status_code == 200
    key = {"X-API-Key": KEY}
    assert c.get("/version", headers=key).json()["limits"]["max_points"] == MAX_POINTS
    assert c.get("/openapi.json", headers=key).json()["info"]["title"] == "corsair"
    assert c.post("/retrieve", json={"category": "chair", "points": GOOD}, headers=key).json()[
        "results"
    ]


def test_no_bad_input_reached_the_index(client, index_dir):
    """Last in this module: not one of the bad POST /models above wrote a model."""
    assert client.get(f"/models/{CAD_ID}").status_code == 404
    assert client.get("/models").json()["total"] == 16
    r = TestClient(create_app(_settings(index_dir)))
    with r as restarted:  # and on disk
        assert restarted.get("/models").json()["total"] == 16
