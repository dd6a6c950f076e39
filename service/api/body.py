"""Request bodies that come as JSON or as a multipart file upload, parsed into one model.

A multipart request carries the cloud as the file part `file` (.ply .pcd .npy .xyz .pts, or a
mesh) and every other field as a form field; `points` must then be absent. Both forms end in the
same pydantic model, so routes see one body type: an upload's `points` is the file's cloud,
already read into an array and validated (ValidatedPoints), never re-encoded for the wire.

Every JSON text the service decodes (a body, a multipart form field) is first checked for its
nesting: arrays and objects more than MAX_JSON_DEPTH inside each other are a 422, before any
parser can recurse on them. A body whose points are nested lists is read by
service/api/list_points.py straight into an array when it is plainly valid, and by the path
below, which names every fault, when it is not.
"""

import json
import re
from functools import cache
from pathlib import PurePath
from typing import TypeVar

import numpy as np
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel, InstanceOf, ValidationError, create_model

from service.api.list_points import parse_list_points
from service.errors import InvalidRequest
from service.pointcloud.readers import read_point_cloud_bytes
from service.pointcloud.validation import ValidatedPoints
from service.settings import LimitSettings

Body = TypeVar("Body", bound=BaseModel)
FILE_FIELD = "file"

# Arrays and objects inside each other. The deepest body the API takes is a batch's,
# {"objects": [{"points": [[x, y, z], ...]}]}: 5. json.loads recurses once per level (a
# RecursionError near 1,000), pydantic's parser stops at about 200.
MAX_JSON_DEPTH = 32
_ESCAPE = re.compile(rb"\\.", re.DOTALL)  # a backslash escape in a JSON string
_STRUCTURE = b'[]{}"'
_NOT_STRUCTURE = bytes(b for b in range(256) if b not in _STRUCTURE)
_STEP = np.zeros(256, dtype=np.int8)  # per byte: +1 opens, -1 closes an array or object
_STEP[list(b"[{")], _STEP[list(b"]}")] = 1, -1
_CHUNK = 2**20


# Models of the routes that parse their own body: FastAPI does not see them, so
# install_openapi adds their schemas to the document's components.
_BODY_MODELS: list[type[BaseModel]] = []


def openapi_body(model: type[BaseModel], upload: bool = True) -> dict:
    """`openapi_extra` documenting the content types of a route that parses its own body: JSON,
    and a multipart upload unless `upload` is False."""
    if model not in _BODY_MODELS:
        _BODY_MODELS.append(model)
    ref = {"$ref": f"#/components/schemas/{model.__name__}"}
    if not upload:
        return {"requestBody": {"required": True, "content": {"application/json": {"schema": ref}}}}
    form = {
        "type": "object",
        "properties": {FILE_FIELD: {"type": "string", "format": "binary"}},
        "required": [FILE_FIELD],
        "description": f"the cloud as a file, other fields of {model.__name__} as form fields",
    }
    content = {"application/json": {"schema": ref}, "multipart/form-data": {"schema": form}}
    return {"requestBody": {"required": True, "content": content}}


def install_openapi(app: FastAPI) -> None:
    """Make app.openapi() include the schemas that openapi_body refers to."""

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title, version=app.version, routes=app.routes, summary=app.summary,
                description=app.description,
            )  # fmt: skip
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for model in _BODY_MODELS:
                js = model.model_json_schema(ref_template="#/components/schemas/{model}")
                for name, definition in js.pop("$defs", {}).items():
                    components.setdefault(name, definition)
                components.setdefault(model.__name__, js)
            _document_error_body(schema)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _document_error_body(schema: dict) -> None:
    """Our handler answers validation errors with the one error body, not FastAPI's default:
    say so in every 422 of the document."""
    default = "#/components/schemas/HTTPValidationError"
    for operation in (op for path in schema.get("paths", {}).values() for op in path.values()):
        for response in operation.get("responses", {}).values():
            media = response.get("content", {}).get("application/json", {})
            if media.get("schema", {}).get("$ref") == default:
                media["schema"] = {"$ref": "#/components/schemas/ErrorBody"}
    components = schema.get("components", {}).get("schemas", {})
    if "ErrorBody" in components:
        components.pop("HTTPValidationError", None)
        components.pop("ValidationError", None)


def json_depth(text: bytes) -> int:
    """How deeply the arrays and objects of the JSON text nest (0 for a number or a string;
    brackets inside strings do not count). About 2 ms per MB, without parsing: the brackets
    and quotes are picked out with bytes.translate and the depth is a running sum, taken a
    million of them at a time (a body of brackets only needs no more memory than that)."""
    if b"\\" in text:
        text = _ESCAPE.sub(b"", text)  # in valid JSON, backslashes occur inside strings only
    tokens = np.frombuffer(text.translate(None, _NOT_STRUCTURE), dtype=np.uint8)
    deepest = depth = quotes = 0
    for start in range(0, len(tokens), _CHUNK):
        chunk = tokens[start : start + _CHUNK]
        steps = _STEP[chunk]
        quote = chunk == ord('"')
        if quote.any() or quotes % 2:  # brackets after an odd number of quotes are in a string
            seen = np.cumsum(quote, dtype=np.int32) + quotes
            steps[(seen & 1).astype(bool)] = 0
            quotes = int(seen[-1])
        running = np.cumsum(steps, dtype=np.int32) + depth
        deepest, depth = max(deepest, int(running.max())), int(running[-1])
    return deepest


def check_json_depth(text: bytes, what: str = "body") -> None:
    """InvalidRequest when the JSON text nests deeper than MAX_JSON_DEPTH."""
    if _openers_at_most(text, MAX_JSON_DEPTH):
        return  # too few brackets to nest deeper: a base64 body, in 0.01 ms instead of 0.2
    depth = json_depth(text)
    if depth > MAX_JSON_DEPTH:
        raise InvalidRequest(
            f"{what} nests JSON arrays and objects {depth} levels deep; at most "
            f"{MAX_JSON_DEPTH} are allowed"
        )


def _openers_at_most(text: bytes, most: int) -> bool:
    """Whether the text holds at most `most` of "[" and "{" (find is a memchr; count is not)."""
    seen = 0
    for opener in b"[{":
        at = text.find(opener)
        while at >= 0:
            seen += 1
            if seen > most:
                return False
            at = text.find(opener, at + 1)
    return True


def _validate(model: type[Body], data: dict) -> Body:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise RequestValidationError(exc.errors()) from None


async def parse_body(request: Request, model: type[Body], limits: LimitSettings) -> Body:
    """The request's body as `model`, from JSON or from a multipart upload (whose cloud is
    held to the point limits as it is read)."""
    content_type = request.headers.get("content-type", "")
    if content_type.startswith("multipart/form-data"):
        return await _parse_multipart(request, model, limits)
    if content_type and not content_type.startswith("application/json"):
        raise InvalidRequest(
            f"unsupported content type {content_type!r}; send application/json or "
            "multipart/form-data with the cloud in a 'file' part"
        )
    return _parse_json(await request.body(), model)


async def parse_json_body(request: Request, model: type[Body]) -> Body:
    """The request's body as `model`, from JSON only (no content type: JSON too)."""
    content_type = request.headers.get("content-type", "")
    if content_type and not content_type.startswith("application/json"):
        raise InvalidRequest(f"unsupported content type {content_type!r}; send application/json")
    return _parse_json(await request.body(), model)


def _parse_json(raw: bytes, model: type[Body]) -> Body:
    if "points" in model.model_fields:
        body = parse_list_points(raw, model, MAX_JSON_DEPTH)  # None unless valid
        if body is not None:
            return body  # type: ignore[return-value]
    check_json_depth(raw)
    try:
        # pydantic's own JSON parser: 2 ms for a 5,000-point body of nested lists, where
        # json.loads and validation take 8.
        return model.model_validate_json(raw)
    except ValueError:
        pass  # said below, in the words of the path that names every fault
    try:
        data = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InvalidRequest(f"body is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise InvalidRequest("body must be a JSON object")
    return _validate(model, data)


async def _parse_multipart(request: Request, model: type[Body], limits: LimitSettings) -> Body:
    form = await request.form()
    upload = form.get(FILE_FIELD)
    if upload is None or isinstance(upload, str):
        raise InvalidRequest(f"multipart body needs the cloud as a file part named {FILE_FIELD!r}")
    if "points" in form:
        raise InvalidRequest("send the cloud either as the 'file' part or as 'points', not both")
    fields = {k: v for k, v in form.items() if k != FILE_FIELD and isinstance(v, str)}
    decoded = _decode_form_fields(fields)  # first: a field's JSON is cheaper than the file
    suffix = PurePath(upload.filename or "").suffix
    # Read and validated here, by as_points, which names the file in its errors.
    xyz = read_point_cloud_bytes(
        await upload.read(), suffix, upload.filename,
        min_points=limits.min_points, max_points=limits.max_points,
    )  # fmt: skip
    points = ValidatedPoints(xyz)
    return _validate(_with_file_points(model), {**decoded, "points": points})


@cache
def _with_file_points(model: type[Body]) -> type[Body]:
    """`model` whose `points` is an upload's cloud as read from its file: taken as it is."""
    name = f"{model.__name__}FromFile"
    return create_model(name, __base__=model, points=(InstanceOf[ValidatedPoints], ...))


def _decode_form_fields(fields: dict[str, str]) -> dict:
    """Form values are strings. JSON lists/objects and null are decoded; the rest stay strings
    for pydantic to coerce ("5" -> 5 for an int field, while a cad_id "5" stays "5")."""
    out: dict = {}
    for key, value in fields.items():
        text = value.strip()
        if text == "null":
            out[key] = None
        elif text[:1] in "[{" and text:
            check_json_depth(text.encode("utf-8", "surrogatepass"), f"form field {key!r}")
            try:
                out[key] = json.loads(text)
            except json.JSONDecodeError:
                raise InvalidRequest(f"form field {key!r} is not valid JSON") from None
        else:
            out[key] = value
    return out
