"""parse_body reads JSON with pydantic's parser and falls back to json.loads + validation for
the bodies it refuses: the fast path must accept exactly what the named-error path accepts. And
the nesting depth every JSON text is checked for first, without parsing it."""

import json

import pytest
from pydantic import ValidationError

from service.api.body import MAX_JSON_DEPTH, check_json_depth, json_depth
from service.api.schemas import RegisterRequest, RetrieveRequest
from service.errors import InvalidRequest

BODIES = [
    '{"category": "chair", "points": [[1, 2, 3]], "top_k": true}',
    '{"category": "chair", "points": [[1, 2, 3]], "top_k": "2"}',
    '{"category": "chair", "points": [[1, 2, 3]], "top_k": 2.0}',
    '{"category": "chair", "points": [[1, 2, 3]], "top_k": 2.5}',
    '{"category": "chair", "points": [["1", 2, 3]]}',
    '{"category": "chair", "points": [[true, 2, 3]]}',
    '{"category": "chair", "points": [[1e400, 2, 3]]}',
    '{"category": "chair", "points": [[1, 2, 3]], "category": "table"}',
    '{"category": "chair", "points": [[1, 2, 3]], "extra": 1}',
    '{"category": "chair", "points": {"dtype": "float32", "shape": [1, 3], "data": "AACAPw=="}}',
    '{"category": "chair", "points": [[1, 2, 3]], "up": [0, "1", 0]}',
    '{"category": "chair", "points": [[1, 2, 3]], "seed": 12345678901234567890}',
    '{"category": 5, "points": [[1, 2, 3]]}',
    '{"category": "chair", "points": [[1, 2, 3]], "refine": "yes"}',
    '{"category": "chair", "points": [[1, 2, 3]], "refine": 1}',
    '{"category": "chair", "points": [[1, 2, 3]], "candidates": ["a", 1]}',
    '{"category": "chair\\u0000", "points": [[1, 2, 3]]}',
]


def _outcome(validate):
    try:
        return "ok", validate().model_dump()
    except ValidationError as exc:
        return "refused", [e["loc"] for e in exc.errors()]


@pytest.mark.parametrize("model", [RegisterRequest, RetrieveRequest])
@pytest.mark.parametrize("body", BODIES)
def test_pydantic_json_parsing_accepts_what_json_loads_and_validation_accept(model, body):
    fast = _outcome(lambda: model.model_validate_json(body))
    slow = _outcome(lambda: model.model_validate(json.loads(body)))
    assert fast[0] == slow[0]
    if fast[0] == "ok":
        assert fast == slow


@pytest.mark.parametrize(
    "text,depth",
    [
        ("1", 0),
        ('"[[[["', 0),  # brackets in a string do not count
        ("[]", 1),
        ('{"a": [[1, 2, 3]]}', 3),
        ('{"objects": [{"points": [[1, 2, 3]]}]}', 5),  # the deepest body the API takes
        ('{"a": "\\"[[[[", "b": [1]}', 2),  # an escaped quote does not end the string
        ('{"a": "\\\\", "b": [[1]]}', 3),  # an escaped backslash does not escape the quote
        ('["[", ["]"], [["{"]]]', 3),
        ("[[[" + "1" + "]]]" * 5, 3),  # unbalanced: the deepest point reached
        ("]]]][[", 0),  # invalid from its first byte: a parser stops there
        ("[" * 100_000 + "]" * 100_000, 100_000),
        ('{"a":' * 1000 + "1" + "}" * 1000, 1000),
    ],
)
def test_json_depth_counts_the_brackets_outside_strings(text, depth):
    assert json_depth(text.encode()) == depth
    if text.startswith(("[", "{")) and text.count("[") == text.count("]"):
        try:
            parsed = json.loads(text)
        except (json.JSONDecodeError, RecursionError):
            return
        assert _depth(parsed) == depth


def _depth(value) -> int:
    if isinstance(value, list):
        return 1 + max((_depth(v) for v in value), default=0)
    if isinstance(value, dict):
        return 1 + max((_depth(v) for v in value.values()), default=0)
    return 0


def test_json_depth_holds_across_its_chunks_of_a_million_brackets():
    n = 2**20 + 5
    assert json_depth(b'["' + b"[" * n + b'", [[1]]]') == 3  # a string across two chunks
    assert json_depth(b"[" * n + b"]" * n) == n
    assert json_depth(b"[]" * n + b"[[[]]]") == 3


def test_the_bound_is_32_levels():
    check_json_depth(b"[" * MAX_JSON_DEPTH + b"]" * MAX_JSON_DEPTH)
    with pytest.raises(InvalidRequest) as excinfo:
        check_json_depth(b"[" * 33 + b"]" * 33, "form field 'up'")
    assert str(excinfo.value) == (
        "form field 'up' nests JSON arrays and objects 33 levels deep; at most 32 are allowed"
    )
