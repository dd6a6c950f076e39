"""Property-based fuzzing of every operation of the service's own OpenAPI document (schemathesis).

Each operation gets a fixed number of generated requests, valid and invalid ones (schemathesis'
positive and negative modes, plus its coverage cases: wrong methods, boundary values), with
Hypothesis derandomised so that CI runs the same cases every time. Every answer must be no 5xx,
carry a status code the document lists for that operation, a documented content type, and a body
that matches the documented schema.

A random cloud almost never passes validation (>= 32 points over >= 16 voxels), so three in four
bodies that carry `points` get a real chair cloud and category instead (and keep only their valid
fields): those requests reach retrieval, registration and the index writes, and their 200/201
answers are checked too.

The whole document runs on an open service; the /models operations (the writes) run again with
CORSAIR_API_KEY set, once with the key sent and once with whatever schemathesis generates for
X-API-Key (no header: a documented 401; a wrong key: a documented 403).
"""

import re
import shutil

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, Phase, settings
from hypothesis import strategies as st
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from model.shapes import generate
from service.api.main import create_app
from service.library import NAME_PATTERN
from service.settings import Settings

KEY = "fuzz-key"
MAX_EXAMPLES = 10  # generated cases per operation (the coverage cases come on top)
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
]
FUZZ = settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,  # each request is bounded by the server's own RANSAC time budget instead
    derandomize=True,  # the same cases on every run
    database=None,  # and no replay of earlier failures: CI is repeatable
    phases=[Phase.explicit, Phase.generate],
    suppress_health_check=list(HealthCheck),
)
CLOUD = generate("chair", 3).sample(300, seed=1).round(4).tolist()

# The document depends on neither the index nor the key: read it from an app never started.
schema = schemathesis.openapi.from_dict(create_app(Settings(reload_interval_s=0)).openapi())


# Fields a plausible body keeps when their generated value is valid (others are dropped).
VALID = {
    "k": lambda v: type(v) is int and 1 <= v <= 100,
    "top_k": lambda v: type(v) is int and 1 <= v <= 10,
    "symmetry_classes": lambda v: type(v) is int and 1 <= v <= 8,
    "seed": lambda v: type(v) is int and v >= 0,
    "refine": lambda v: type(v) is bool,
    "time_budget_ms": lambda v: type(v) in (int, float) and v > 0,
    "source": lambda v: type(v) is str and len(v) <= 256,
    "cad_id": lambda v: type(v) is str and re.fullmatch(NAME_PATTERN, v) is not None,
}


def _plausible(body, upload: bool):
    """`body` with a real chair cloud and category wherever it carries points, and only the
    other fields whose generated values are valid (a /register cad_id would be unknown)."""
    if isinstance(body, dict) and isinstance(body.get("objects"), list):
        return {"objects": [_plausible(o, upload) for o in body["objects"][:4]]}
    if not (isinstance(body, dict) and "points" in body):
        return body
    kept = {k: v for k, v in body.items() if k in VALID and VALID[k](v)}
    if not upload:
        kept.pop("cad_id", None)
    return {**kept, "points": CLOUD, "category": "chair"}


@schema.hook
def flatmap_body(context, body):
    upload = context.operation is not None and context.operation.path == "/models"
    return st.sampled_from([_plausible(body, upload)] * 3 + [body])


def fuzz_settings(index_dir, api_key: str | None) -> Settings:
    """Small limits and a small RANSAC budget, so that a valid generated request is cheap."""
    return Settings(
        index_dir=index_dir,
        reload_interval_s=0,
        api_key=api_key,
        limits={"min_points": 32, "max_points": 2_000, "max_body_bytes": 1_000_000,
                "time_budget_ms": 300},
        ransac={"max_iterations": 200, "screen_iterations": 100, "finalists": 1},
        refine={"icp_iterations": 3},
    )  # fmt: skip


def _served(small_index, tmp_path_factory, key: str | None):
    index_dir = shutil.copytree(small_index, tmp_path_factory.mktemp("fuzz") / "index")
    app = create_app(fuzz_settings(index_dir, key))
    with TestClient(app):  # runs the lifespan: the pipeline is loaded into app.state
        yield app


@pytest.fixture(scope="module")
def open_app(small_index, tmp_path_factory):
    yield from _served(small_index, tmp_path_factory, None)


@pytest.fixture(scope="module")
def keyed_app(small_index, tmp_path_factory):
    yield from _served(small_index, tmp_path_factory, KEY)


@schema.parametrize()
@FUZZ
def test_every_operation_answers_as_documented(case, open_app):
    case.call_and_validate(app=open_app, checks=CHECKS)


@pytest.mark.parametrize("send_key", [True, False], ids=["key-sent", "key-generated"])
@schema.include(path_regex="^/models").parametrize()
@FUZZ
def test_the_library_answers_as_documented_with_an_api_key(case, keyed_app, send_key):
    """key-sent: the configured key on every request; key-generated: whatever schemathesis
    puts in X-API-Key (nothing, or a wrong key), so every write is refused."""
    headers = {"X-API-Key": KEY} if send_key else {}
    response = case.call_and_validate(app=keyed_app, headers=headers, checks=CHECKS)
    if not send_key and case.method in ("POST", "DELETE") and response.status_code != 405:
        assert response.status_code in (401, 403), response.text
