"""parse_body reads JSON with pydantic's parser and falls back to json.loads + validation for
the bodies it refuses: the fast path must accept exactly what the named-error path accepts."""

import json

import pytest
from pydantic import ValidationError

from service.api.schemas import RegisterRequest, RetrieveRequest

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
