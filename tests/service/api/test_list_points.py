"""A body's nested-list points read straight into an array (service/api/list_points.py): the
same doubles as pydantic's parse, for every body it takes, and every other body left to the
usual parse, whose answer (a body or its error) is then the one it always was."""

import json
import math

import numpy as np
import pytest
from fastapi.exceptions import RequestValidationError

from service.api.body import _parse_json, check_json_depth
from service.api.list_points import parse_list_points
from service.api.point_schemas import DecodeRequest
from service.api.schemas import RegisterRequest, RetrieveRequest
from service.errors import InvalidRequest

TAKEN = [
    '{"category": "chair", "points": [[1, 2, 3]]}',
    '{"points": [[1, 2, 3], [4, 5, 6]], "category": "chair", "top_k": 2}',
    '{"category":"chair","points":[[0.1,-0.2,3e-5],[1E+2,-0.0,0.5e1]]}',
    '{ "category" : "chair" , "points" : [[ 1 , 2 , 3 ] ,\n [ 4 , 5 , 6 ]] , "seed" : 1 }',
    '{"category": "chair", "points": [[-0, 0, -0.0]]}',  # pydantic's -0 is -0.0
    '{"category": "chair", "points": [[1e400, -1e400, 1e-400]]}',  # inf: as_points refuses it
    '{"category": "chair", "points": [[4.9e-324, 2.2250738585072011e-308, 1.79769e308]]}',
    '{"category": "chair", "points": [[18446744073709551616, 9007199254740993, -5]]}',
    '{"category": "chair", "points": [[0.30000000000000004, 0.1, 1.0000000000000002]]}',
    '{"category": "chair", "points": [[1, 2, 3]], "top_k": "2", "refine": "true"}',  # coerced
    '{"category": "chair", "points": [[1, 2, 3]], "category": "table"}',  # the last one, as before
]

LEFT = [
    '{"category": "chair", "points": []}',  # empty: as_points says so
    '{"category": "chair", "points": [[1, 2]]}',  # not triples: as_points says so
    '{"category": "chair", "points": [[1, 2, 3, 4]]}',
    '{"category": "chair", "points": [[1, 2, 3], [4, 5]]}',
    '{"category": "chair", "points": [1, 2, 3]}',
    '{"category": "chair", "points": [[[1], 2, 3]]}',
    '{"category": "chair", "points": [["1", 2, 3]]}',  # strict: a string is no coordinate
    '{"category": "chair", "points": [[true, 2, 3]]}',
    '{"category": "chair", "points": [[null, 2, 3]]}',
    '{"category": "chair", "points": [[NaN, 2, 3]]}',
    '{"category": "chair", "points": [[1., 2, 3]]}',  # not JSON numbers
    '{"category": "chair", "points": [[01, 2, 3]]}',
    '{"category": "chair", "points": [[+1, 2, 3]]}',
    '{"category": "chair", "points": [[1 2, 3]]}',
    '{"category": "chair", "points": [[,1, 2]]}',
    '{"category": "chair", "points": [[1, 2, 3]][[4, 5, 6]]}',
    '{"category": "chair", "points": [[1, 2, 3]]',  # cut short
    '{"category": "chair", "points": [ [1, 2, 3] ]}',  # taken by the usual parse: same answer
    '{"category": "chair", "points": [[1, 2, 3]], "points": [[4, 5, 6]]}',  # two: last wins
    '{"category": "chair", "points": [[1, 2, 3]], "extra": {"points": 1}}',  # a second "points"
    '{"category": "chair", "\\u0070oints": [[4, 5, 6]], "x": {"points": [[1, 2, 3]]}}',
    '{"category": "chair\\"points", "points": [[1, 2, 3]]}',  # an escape: left, same answer
    '{"category": "chair", "x": {"points": [[1, 2, 3]]}}',  # not top level: points missing
    '{"category": "points", "points": [[1, 2, 3]]}',  # the word as a value first
    '{"category": 5, "points": [[1, 2, 3]]}',  # another field wrong: its error, as before
    '{"category": "chair", "points": [[1, 2, 3]], "top_k": 0}',
    '{"category": "chair", "points": [[1, 2, 3]], "up": ' + "[" * 40 + "]" * 40 + "}",  # deep
    '{"category": "chair", "points": [[1, 2, 3]], "up": [[[]]], "seed": 1}',
    '[{"points": [[1, 2, 3]]}]',
    '{"category": "chair", "points": [[1, 2, 3]]} trailing',
]
LEFT_BYTES = [
    *(body.encode() for body in LEFT),
    b'{"category": "chair", "points": [[1, 2, \xff]]}',  # not UTF-8
    b'{"category": "ch\xffair", "points": [[1, 2, 3]]}',
]


def _usual(raw: bytes, model):
    """What the parse answered before the fast path: the body, or the error's class and text."""
    try:
        check_json_depth(raw)
    except InvalidRequest as exc:
        return InvalidRequest, str(exc)
    try:
        return model.model_validate_json(raw)
    except ValueError:
        pass
    try:
        data = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        return InvalidRequest, f"body is not valid JSON: {exc}"
    if not isinstance(data, dict):
        return InvalidRequest, "body must be a JSON object"
    try:
        return model.model_validate(data)
    except ValueError as exc:
        return RequestValidationError, exc.errors()


def _outcome(raw: bytes, model):
    try:
        return _parse_json(raw, model)
    except InvalidRequest as exc:
        return InvalidRequest, str(exc)
    except RequestValidationError as exc:
        return RequestValidationError, exc.errors()


def _bits(points) -> bytes:
    return np.asarray(points, dtype=np.float64).tobytes()  # -0.0 and 0.0 differ here


@pytest.mark.parametrize("model", [RegisterRequest, RetrieveRequest, DecodeRequest])
@pytest.mark.parametrize("body", TAKEN)
def test_a_plain_body_is_read_to_the_doubles_pydantic_reads(model, body):
    raw = body.encode()
    fast = parse_list_points(raw, model, 32)
    assert fast is not None
    usual = model.model_validate_json(raw)
    assert isinstance(fast.points, np.ndarray) and fast.points.shape == (len(usual.points), 3)
    assert _bits(fast.points) == _bits(usual.points)
    assert fast.model_dump(exclude={"points"}) == usual.model_dump(exclude={"points"})
    assert isinstance(fast, model)


@pytest.mark.parametrize("raw", LEFT_BYTES)
def test_any_other_body_is_left_to_the_usual_parse_and_answered_as_before(raw):
    assert parse_list_points(raw, RegisterRequest, 32) is None
    got, usual = _outcome(raw, RegisterRequest), _usual(raw, RegisterRequest)
    if isinstance(usual, RegisterRequest):
        assert repr(got.model_dump()) == repr(usual.model_dump())  # NaN != NaN
    else:
        assert got == usual


def test_a_deep_body_keeps_its_nesting_error():
    raw = b'{"category": "chair", "points": [[1, 2, 3]], "up": ' + b"[" * 40 + b"]" * 40 + b"}"
    with pytest.raises(InvalidRequest, match="nests JSON arrays and objects 41 levels deep"):
        _parse_json(raw, RegisterRequest)


def _spellings(x: float) -> list[str]:
    return [repr(x), f"{x:.17g}", f"{x:.3e}", f"{x:.9g}", f"{x:.20f}".rstrip("0") + "0"]


def test_random_numbers_in_every_spelling_read_as_pydantic_reads_them():
    rng = np.random.default_rng(7)
    values = np.concatenate(
        [
            rng.normal(scale=1.0, size=300),
            rng.normal(scale=1e-3, size=100),
            rng.uniform(-1e6, 1e6, size=100),
            np.ldexp(rng.uniform(1, 2, size=50), rng.integers(-1074, 1023, size=50)),
            [0.0, -0.0, 1.0, -1.0, 5e-324, 1e-310, 1.7976931348623157e308, math.pi],
        ]
    )
    texts = [s for x in values for s in _spellings(float(x))]
    texts += [str(int(x)) for x in rng.integers(-(2**62), 2**62, size=60)]
    texts += ["-0", "0", "1e5", "1E-5", "-1.5E+10", "123456789012345678901234567890"]
    texts += ["3" * 40 + "e-40", "0." + "9" * 30]
    while len(texts) % 3:
        texts.append("1")
    triples = [texts[i : i + 3] for i in range(0, len(texts), 3)]
    raw = ('{"category": "chair", "points": [' + ",".join(
        "[" + ", ".join(t) + "]" for t in triples
    ) + "]}").encode()  # fmt: skip
    fast = parse_list_points(raw, RegisterRequest, 32)
    assert fast is not None
    assert _bits(fast.points) == _bits(RegisterRequest.model_validate_json(raw).points)


def test_register_answers_the_same_to_lists_and_to_base64(client_and_cloud):
    """The same float32 cloud as nested lists and as base64: the same answer, to the bit."""
    from service.api.points import encode_points

    client, cloud = client_and_cloud
    answers = []
    for points in (cloud.tolist(), encode_points(cloud)):
        body = {"category": "chair", "points": points, "seed": 3, "top_k": 2}
        r = client.post("/register", json=body)
        assert r.status_code == 200, r.text
        answers.append({k: v for k, v in r.json().items() if k != "timing_ms"})
    assert answers[0] == answers[1]
    hits = [
        client.post("/retrieve", json={"category": "chair", "points": points, "k": 3}).json()
        for points in (cloud.tolist(), encode_points(cloud))
    ]
    assert hits[0]["results"] == hits[1]["results"]


def test_a_bad_cloud_in_lists_gets_the_error_it_always_got(client_and_cloud):
    client, cloud = client_and_cloud
    bad = cloud.astype(np.float64)
    bad[5, 1] = 1e400
    raw = json.dumps({"category": "chair", "points": bad.tolist()}).replace("Infinity", "1e400")
    r = client.post("/register", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert r.json()["error"]["type"] == "invalid_point_cloud"
    few = client.post("/register", json={"category": "chair", "points": cloud[:3].tolist()})
    assert few.status_code == 422 and "points" in few.json()["error"]["message"]


@pytest.fixture(scope="module")
def client_and_cloud(settings):
    from fastapi.testclient import TestClient

    from model.shapes import generate
    from service.api.main import create_app

    cloud = generate("chair", 3).sample(2000, seed=11).astype(np.float32)
    with TestClient(create_app(settings)) as client:
        yield client, cloud
