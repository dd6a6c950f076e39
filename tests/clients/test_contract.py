"""The SDK against the service's live OpenAPI document, so the two cannot drift:

- every response body the service documents has an SDK model of the same name, holding every
  documented field with a type that accepts the documented one (nested models included);
- every request the SDK sends (each method, every option, JSON and multipart) goes to a
  documented operation, with documented query parameters and body fields of documented types;
- the SDK calls every documented operation but /metrics (Prometheus text, not for the SDK);
- the scale option travels in every form that takes it, and only when given.
"""

import email.parser
import email.policy
import json
import re

import httpx
import numpy as np
import pytest

import corsair_client
from model.shapes import generate

NOT_FOR_THE_SDK = {("GET", "/metrics")}


@pytest.fixture(scope="module")
def openapi(server) -> dict:
    return httpx.get(server.url + "/openapi.json").raise_for_status().json()


def _resolve(schema: dict, defs: dict) -> dict:
    while "$ref" in schema:
        schema = defs[schema["$ref"].rsplit("/", 1)[-1]]
    return schema


def _values(schema: dict) -> list | None:
    return schema.get("enum", [schema["const"]] if "const" in schema else None)


def _type(schema: dict) -> str | None:
    values = _values(schema)
    if "type" in schema or not values:
        return schema.get("type")
    return {str: "string", bool: "boolean", int: "integer", float: "number"}[type(values[0])]


def _mismatches(sdk: dict, svc: dict, sdk_defs: dict, svc_defs: dict, where: str) -> list[str]:
    """Why values valid under the service's schema `svc` may not parse under the SDK's `sdk`."""
    sdk, svc = _resolve(sdk, sdk_defs), _resolve(svc, svc_defs)
    recurse = lambda a, b, w: _mismatches(a, b, sdk_defs, svc_defs, w)  # noqa: E731
    if "anyOf" in svc:
        return [m for variant in svc["anyOf"] for m in recurse(sdk, variant, where)]
    if "anyOf" in sdk:
        tries = [recurse(variant, svc, where) for variant in sdk["anyOf"]]
        return [] if any(not t for t in tries) else [f"{where}: no SDK variant accepts {svc}"]
    if _type(sdk) is None:
        return []  # the SDK takes anything here
    if _type(sdk) != _type(svc) and (_type(sdk), _type(svc)) != ("number", "integer"):
        return [f"{where}: SDK type {_type(sdk)}, service type {_type(svc)}"]
    if _values(sdk) is not None and not set(_values(svc) or ["<any>"]) <= set(_values(sdk)):
        return [f"{where}: SDK values {_values(sdk)}, service values {_values(svc)}"]
    found = []
    if _type(svc) == "array" and "items" in sdk and "items" in svc:
        found += recurse(sdk["items"], svc["items"], f"{where}[]")
    if isinstance(svc.get("additionalProperties"), dict):
        more = sdk.get("additionalProperties", {})
        found += recurse(more if isinstance(more, dict) else {}, svc["additionalProperties"], where)
    for name, prop in svc.get("properties", {}).items():
        if name not in sdk.get("properties", {}):
            found.append(f"{where}.{name}: documented by the service, missing in the SDK")
        else:
            found += recurse(sdk["properties"][name], prop, f"{where}.{name}")
    return found


def _operations(openapi: dict):
    for path, methods in openapi["paths"].items():
        for method, op in methods.items():
            if (method.upper(), path) not in NOT_FOR_THE_SDK:
                yield method.upper(), path, op


def test_every_documented_answer_parses_into_an_sdk_model(openapi):
    defs = openapi["components"]["schemas"]
    names = set()
    for _, _, op in _operations(openapi):
        for answer in op["responses"].values():
            ref = answer.get("content", {}).get("application/json", {}).get("schema", {})
            if "$ref" in ref:
                names.add(ref["$ref"].rsplit("/", 1)[-1])
    assert {"RegisterResponse", "ModelWritten", "ErrorBody", "Version"} <= names
    assert {"ModelPoints", "DemoScan", "DecodedPoints"} <= names
    problems = []
    for name in sorted(names):
        model = getattr(corsair_client, name, None)
        if model is None:
            problems.append(f"{name}: no SDK model of that name")
            continue
        sdk = model.model_json_schema()
        problems += _mismatches(sdk, defs[name], sdk.get("$defs", {}), defs, name)
    assert not problems, "\n".join(problems)


def _conforms(value, schema: dict, defs: dict, where: str) -> list[str]:
    """Why the JSON value the SDK sent is not valid under the service's schema."""
    schema = _resolve(schema, defs)
    if "anyOf" in schema:
        tries = [_conforms(value, s, defs, where) for s in schema["anyOf"]]
        return [] if any(not t for t in tries) else [m for t in tries for m in t]
    if _values(schema) is not None and value not in _values(schema):
        return [f"{where}: {value!r} not in {_values(schema)}"]
    kinds = {
        "string": str,
        "integer": int,
        "number": (int, float),
        "boolean": bool,
        "null": type(None),
        "array": list,
        "object": dict,
    }
    kind = _type(schema)
    if kind and (
        not isinstance(value, kinds[kind]) or isinstance(value, bool) != (kind == "boolean")
    ):
        return [f"{where}: {value!r} is not {kind}"]
    found = []
    if kind == "array":
        items = schema.get("prefixItems") or [schema.get("items", {})] * len(value)
        for i, (item, sub) in enumerate(zip(value[:20], items, strict=False)):
            found += _conforms(item, sub, defs, f"{where}[{i}]")
    if kind == "object" and "properties" in schema:
        unknown = [k for k in value if k not in schema["properties"]]
        found += [f"{where}.{k}: not in the service's schema" for k in unknown]
        found += [f"{where}.{k}: required" for k in schema.get("required", []) if k not in value]
        for k, v in value.items():
            if k in schema["properties"]:
                found += _conforms(v, schema["properties"][k], defs, f"{where}.{k}")
    return found


def _form_fields(request: httpx.Request) -> dict[str, str]:
    """The parts of a multipart body: name -> text (the file part: its file name)."""
    head = f"Content-Type: {request.headers['content-type']}\r\n\r\n".encode()
    message = email.parser.BytesParser(policy=email.policy.default).parsebytes(
        head + request.content
    )
    parts = {}
    for part in message.iter_parts():
        name = part.get_param("name", header="content-disposition")
        parts[name] = part.get_filename() or part.get_content()
    return parts


def _every_call(c, tmp_path, kind: str) -> None:
    """Each SDK method once, with every option it has; both upload forms."""
    chair = generate("chair", 3).sample(2000, seed=7)
    np.save(tmp_path / "q.npy", chair)
    pool, up = ["demo-chair-0003", "demo-chair-0004"], [0.0, 1.0, 0.0]
    options = dict(
        top_k=2,
        seed=0,
        up=up,
        symmetry_classes=2,
        refine=True,
        candidates=pool,
        time_budget_ms=2000,
    )
    scaled = dict(scale="estimate", scale_range=(0.5, 2.0))
    c.health(), c.ready(), c.version()
    c.retrieve(chair, "chair", k=2, candidates=pool, up=up, **scaled)
    c.retrieve(tmp_path / "q.npy", "chair", k=2, candidates=pool, up=up, **scaled)
    c.register(chair, "chair", **options, **scaled)
    c.register(tmp_path / "q.npy", "chair", cad_id="demo-chair-0003", **options, **scaled)
    c.register_batch(
        [{"points": chair, "category": "chair", "cad_id": "demo-chair-0003", **options, **scaled}]
    )
    c.list_models("chair", offset=1, limit=5)
    cad_id = f"contract-{kind}"
    c.add_model(chair, cad_id, "chair", symmetry_classes=2, source="contract test")
    c.add_model(tmp_path / "q.npy", cad_id, "chair", symmetry_classes=2, source="again")
    c.get_model(cad_id, category="chair")
    c.get_model_points(cad_id, category="chair", max_points=100)
    c.delete_model(cad_id, category="chair")
    c.demo_scan(
        category="chair", cad_id="demo-chair-0003", partial=True, seed=1, n_points=500, scale=1.4
    )
    c.decode_points(chair)
    c.decode_points(tmp_path / "q.npy")


def _recording(kind: str, sent: list[httpx.Request]) -> httpx.Client | httpx.AsyncClient:
    """An http client that keeps every request it sends, body read."""
    if kind == "sync":
        return httpx.Client(event_hooks={"request": [lambda r: sent.append(r) or r.read()]})

    async def record(request):
        sent.append(request)
        await request.aread()

    return httpx.AsyncClient(event_hooks={"request": [record]})


def _body_problems(request: httpx.Request, op: dict, defs: dict, where: str) -> list[str]:
    documented = op["requestBody"]["content"]
    schema = _resolve(documented["application/json"]["schema"], defs)
    if not request.headers.get("content-type", "").startswith("multipart/form-data"):
        return _conforms(json.loads(request.content), schema, defs, where)
    fields = _form_fields(request)
    found = [] if "multipart/form-data" in documented else [f"{where}: multipart undocumented"]
    found += [] if "file" in fields else [f"{where}: no file part"]
    unknown = [k for k in fields if k != "file" and k not in schema["properties"]]
    return found + [f"{where}: form field {k!r} not in the service's schema" for k in unknown]


def test_every_request_the_sdk_sends_is_documented(openapi, server, kind, connect, tmp_path):
    sent: list[httpx.Request] = []
    client = connect(
        base_url=server.url, api_key=server.api_key, http_client=_recording(kind, sent)
    )
    _every_call(client, tmp_path, kind)
    defs, problems, called = openapi["components"]["schemas"], [], set()
    templates = [
        (m, re.sub(r"\{\w+\}", "[^/]+", p) + "$", p, op) for m, p, op in _operations(openapi)
    ]
    for request in sent:
        where = f"{request.method} {request.url.path}"
        match = [
            (p, op)
            for m, rx, p, op in templates
            if m == request.method and re.match(rx, request.url.path)
        ]
        if not match:
            problems.append(f"{where}: not a documented operation")
            continue
        path, op = match[0]
        called.add((request.method, path))
        query = {p["name"] for p in op.get("parameters", []) if p["in"] == "query"}
        unknown = [k for k in request.url.params if k not in query]
        problems += [f"{where}: query parameter {k!r} undocumented" for k in unknown]
        if request.content:
            problems += _body_problems(request, op, defs, where)
    documented = {(m, p) for m, p, _ in _operations(openapi)}
    problems += [f"{m} {p}: documented, never called by the SDK" for m, p in documented - called]
    assert not problems, "\n".join(problems)


def _sent_fields(request: httpx.Request) -> dict:
    """The fields of a request's body, decoded as the server decodes them: a batch's first
    object, a multipart form's fields (JSON lists decoded), else the JSON body."""
    if request.headers["content-type"].startswith("multipart/form-data"):
        form = _form_fields(request)
        return {k: json.loads(v) if v.startswith("[") else v for k, v in form.items()}
    body = json.loads(request.content)
    return body["objects"][0] if "objects" in body else body


def test_the_scale_option_is_sent_in_every_form_and_only_when_given(
    server, kind, connect, tmp_path
):
    sent: list[httpx.Request] = []
    c = connect(base_url=server.url, http_client=_recording(kind, sent))
    chair = generate("chair", 3).sample(2000, seed=7)
    np.save(tmp_path / "q.npy", chair)
    cad = dict(cad_id="demo-chair-0003", seed=0)
    c.register(chair, "chair", **cad)
    c.retrieve(chair, "chair", k=1)
    plain = [r for r in sent if r.url.path != "/version"]
    assert len(plain) == 2
    assert all({"scale", "scale_range"}.isdisjoint(_sent_fields(r)) for r in plain)
    sent.clear()
    scaled = dict(scale="estimate", scale_range=np.array([0.8, 1.25]))  # a numpy range too
    for points in (chair, tmp_path / "q.npy"):
        c.register(points, "chair", **cad, **scaled)
        c.retrieve(points, "chair", k=1, **scaled)
    c.register_batch([{"points": chair, "category": "chair", **cad, **scaled}])
    assert len(sent) == 5
    for request in sent:
        fields = _sent_fields(request)
        assert (fields["scale"], fields["scale_range"]) == ("estimate", [0.8, 1.25]), request


def test_the_scale_fields_of_the_answers_are_documented_as_the_sdk_reads_them(openapi):
    """s is a number on every pose (never null: a failed alternative has one too) and a hit's
    scale is a number or null; the SDK's defaults (1, None) parse servers that send neither."""
    defs = openapi["components"]["schemas"]
    for name in ("RegisterResponse", "OtherPose", "Alternative"):
        assert defs[name]["properties"]["s"]["type"] == "number", name
        assert getattr(corsair_client, name).model_fields["s"].default == 1.0
    hit = defs["RetrieveHit"]["properties"]["scale"]
    assert {v.get("type") for v in hit["anyOf"]} == {"number", "null"}
    assert corsair_client.RetrieveHit.model_fields["scale"].default is None
    for name in ("RegisterRequest", "RetrieveRequest"):
        props = defs[name]["properties"]
        assert (
            props["scale"]["enum"] == ["fixed", "estimate"] and props["scale"]["default"] == "fixed"
        )
