"""A JSON body's `points` sent as nested lists, read straight into an array.

pydantic takes about 2 ms to validate the 15,000 numbers of a 5,000-point cloud as lists of
lists, and the pipeline another 1.1 ms to turn those 5,000 lists into an array. Here the numbers
are validated as one flat list, by the same pydantic float type (`StrictFloat`, so the same
parser reads the same text to the same doubles: "-0" is -0.0, 1e400 is inf), and copied into
an array at C speed: about half the time in all.

`parse_list_points` is the fast path of service/api/body.py, taken only for a body it can prove
is a valid one: the body without its points array validates as the model, and the array is
``[[x, y, z], ...]`` of plain numbers. For any other body it returns None, and the usual parse
runs, with its exact errors: a body is never refused here.
"""

import array
from functools import cache
from typing import Any

import numpy as np
from pydantic import BaseModel, StrictFloat, TypeAdapter, ValidationError, create_model

_KEY = b'"points"'
_SPACE = b" \t\r\n"
_NUMBER = b"0123456789+-.eE"
_NUMBERS = TypeAdapter(list[StrictFloat])  # the element type of service.api.points.Points
# What the body without its points array holds in their place: the model's `points` must come
# back as this string, or the array was not the body's top-level points.
_SENTINEL = "corsair:points-array"


def parse_list_points(raw: bytes, model: type[BaseModel], max_depth: int) -> BaseModel | None:
    """The body as `model` with its points as an (N, 3) float64 array, or None when the body
    is not plainly valid JSON with a top-level `points` of N >= 1 lists of 3 numbers and
    other fields that validate, or has more than `max_depth` brackets besides (the caller's
    usual parse and nesting check then say what is wrong)."""
    span = _points_span(raw)
    if span is None:
        return None
    start, end = span
    rest = raw[:start] + b'"' + _SENTINEL.encode() + b'"' + raw[end:]
    xyz = _triples(raw[start:end])
    if xyz is None or b"\\" in rest:  # an escape could spell another "points" key
        return None
    if rest.count(b"[") + rest.count(b"{") > max_depth:  # it might nest too deeply
        return None
    try:
        body = _with_any_points(model).model_validate_json(rest)
    except ValueError:
        return None
    if body.points != _SENTINEL:  # type: ignore[attr-defined]
        return None
    return body.model_copy(update={"points": xyz})


def _points_span(raw: bytes) -> tuple[int, int] | None:
    """Where the value of the one `"points"` key starts, and the last `]]` of the body ends (a
    list of lists of numbers ends in the only one: if the array ended before, _triples finds
    more than numbers in between); None when there is no such key, or more than one."""
    key = raw.find(_KEY)
    if key < 0:
        return None
    i = _skip_space(raw, key + len(_KEY))
    if raw[i : i + 1] != b":":
        return None
    start = _skip_space(raw, i + 1)
    if raw[start : start + 2] != b"[[":
        return None
    end = raw.rfind(b"]]", start)  # from the end: the fields after the points are short
    if end < 0 or raw.find(_KEY, end) >= 0:  # a second "points": left to the usual parse
        return None
    return start, end + 2


def _skip_space(raw: bytes, i: int) -> int:
    while raw[i : i + 1] and raw[i : i + 1] in _SPACE:
        i += 1
    return i


def _triples(text: bytes) -> np.ndarray | None:
    """The (N, 3) float64 array of ``[[x, y, z], ...]`` text (N >= 1), None for other text."""
    # Without the numbers and spaces, exactly "[" + "[,,]," * (N - 1) + "[,,]]" must remain.
    structure = text.translate(None, _NUMBER + _SPACE)
    n, odd = divmod(len(structure) - 1, 5)
    if odd or n < 1 or structure != b"[" + b"[,,]," * (n - 1) + b"[,,]]":
        return None
    try:
        values = _NUMBERS.validate_json(b"[" + text.translate(None, b"[]") + b"]")
    except ValidationError:  # not JSON numbers: "1.", "01", "--1"
        return None
    if len(values) != 3 * n:
        return None
    return np.frombuffer(array.array("d", values), dtype=np.float64).reshape(n, 3)


@cache
def _with_any_points(model: type[BaseModel]) -> type[BaseModel]:
    """`model` whose `points` takes anything: it receives the sentinel."""
    return create_model(f"{model.__name__}ListPoints", __base__=model, points=(Any, ...))
