"""What the sync and async clients share: configuration, the request of every endpoint (a
`Call`), the check against the server's limits, the retry decision and the reading of answers.
The clients add only the sending."""

from __future__ import annotations

import json
import logging
import os
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from time import monotonic
from typing import Any, Literal
from urllib.parse import quote

import httpx
from pydantic import BaseModel, ValidationError

from corsair_client import _models as m
from corsair_client._errors import RequestTooLargeError, ResponseValidationError, status_error
from corsair_client._points import PointsLike, to_json_payload, to_payload
from corsair_client._retry import DEFAULT_DEADLINE, retry_delay, should_retry

log = logging.getLogger("corsair_client")

VERSION = "0.5.0"
DEFAULT_BASE_URL = "http://127.0.0.1:8000"
WAITED_HEADER = "X-Corsair-Waited"  # on a retry: seconds since the call's first try
# add_model sends a fresh key per call, the same on each of its retries: a retry of an upload
# that landed gets the first answer and writes nothing, so it never overwrites a newer upload.
IDEMPOTENCY_HEADER = "Idempotency-Key"
# A registration runs up to the server's time budget (5 s by default) per object, so reads
# may take a while; a dead host should fail fast.
DEFAULT_TIMEOUT = httpx.Timeout(60.0, connect=5.0)
Timeout = float | httpx.Timeout
# "fixed": the CAD model at its catalog size (s = 1); "estimate": its size s is estimated too.
Scale = Literal["fixed", "estimate"]
# The keyword options of register(), which are also the keys of a register_batch() object.
REGISTER_OPTIONS = (
    "cad_id", "top_k", "seed", "up", "symmetry_classes", "refine", "candidates", "time_budget_ms",
    "scale", "scale_range",
)  # fmt: skip


@dataclass(frozen=True)
class Call:
    """One endpoint's request, and the model its answer parses into (None: no body)."""

    method: str
    path: str
    model: type[BaseModel] | None
    params: dict[str, Any] | None = None
    json: Any = None
    form: dict[str, str] | None = None  # with `file`: a multipart upload
    file: tuple[str, bytes] | None = None
    headers: dict[str, str] | None = None  # the same on every try of the call
    # A body the server limits (CORSAIR_LIMITS__*): checked against GET /version's `limits`
    # before it is sent. `counts`: the points of each cloud it carries, where known (not of a
    # file the server reads); `objects`: a batch's length.
    limited: bool = False
    counts: tuple[int, ...] = ()
    objects: int | None = None


def _given(**values: Any) -> dict[str, Any]:
    return {k: v for k, v in values.items() if v is not None}


def _form_value(value: Any) -> str:
    """Form fields are strings; the server decodes JSON lists and objects."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return json.dumps(value) if isinstance(value, (list, tuple, dict)) else str(value)


def _with_points(
    method: str, path: str, model: type[BaseModel], points: PointsLike, fields: dict
) -> Call:
    payload = to_payload(points)
    counts = () if payload.count is None else (payload.count,)
    if payload.file is not None:
        form = {k: _form_value(v) for k, v in fields.items()}
        return Call(method, path, model, form=form, file=payload.file, limited=True)
    body = {**fields, "points": payload.points}
    return Call(method, path, model, json=body, limited=True, counts=counts)


def _floats(values: Sequence[float] | None) -> list[float] | None:
    """A list of floats for the wire, from any sequence of numbers (a numpy vector too)."""
    return None if values is None else [float(v) for v in values]


def _register_fields(category: str | None, options: Mapping[str, Any]) -> dict[str, Any]:
    unknown = set(options) - set(REGISTER_OPTIONS)
    if unknown:
        raise TypeError(f"unknown register options {sorted(unknown)}; known: {REGISTER_OPTIONS}")
    fields = _given(category=category, **options)
    for name in ("up", "scale_range"):
        if name in fields:
            fields[name] = _floats(fields[name])
    if "candidates" in fields:
        fields["candidates"] = list(fields["candidates"])
    return fields


def _model_path(cad_id: str) -> str:
    return "/models/" + quote(cad_id, safe="")


def retrieve(
    points: PointsLike,
    category: str | None,
    k: int | None,
    candidates: Sequence[str] | None,
    up: Sequence[float] | None = None,
    scale: Scale | None = None,
    scale_range: Sequence[float] | None = None,
) -> Call:
    pool = None if candidates is None else list(candidates)
    fields = _given(category=category, k=k, candidates=pool, up=_floats(up))
    fields.update(_given(scale=scale, scale_range=_floats(scale_range)))
    return _with_points("POST", "/retrieve", m.RetrieveResponse, points, fields)


def register(points: PointsLike, category: str | None, options: Mapping[str, Any]) -> Call:
    fields = _register_fields(category, options)
    return _with_points("POST", "/register", m.RegisterResponse, points, fields)


def register_batch(objects: Sequence[Mapping[str, Any]]) -> Call:
    bodies, counts = [], []
    for obj in objects:
        options = {k: v for k, v in obj.items() if k not in ("points", "category")}
        fields = _register_fields(obj.get("category"), options)
        payload = to_json_payload(obj["points"])
        bodies.append({**fields, "points": payload.points})
        counts += [] if payload.count is None else [payload.count]
    return Call(
        "POST", "/register/batch", m.RegisterBatchResponse, json={"objects": bodies},
        limited=True, counts=tuple(counts), objects=len(bodies),
    )  # fmt: skip


def list_models(category: str | None, offset: int, limit: int) -> Call:
    params = _given(category=category, offset=offset, limit=limit)
    return Call("GET", "/models", m.ModelList, params=params)


def get_model(cad_id: str, category: str | None) -> Call:
    return Call("GET", _model_path(cad_id), m.ModelInfo, params=_given(category=category))


def get_model_points(cad_id: str, category: str | None, max_points: int | None) -> Call:
    params = _given(category=category, max_points=max_points)
    return Call("GET", _model_path(cad_id) + "/points", m.ModelPoints, params=params)


def demo_scan(
    category: str | None,
    cad_id: str | None,
    partial: bool,
    seed: int,
    n_points: int | None,
    scale: float | None = None,
) -> Call:
    # httpx sends a bool as true / false, as FastAPI reads it.
    params = _given(category=category, cad_id=cad_id, partial=partial, seed=seed, n_points=n_points)
    params.update(_given(scale=scale))
    return Call("GET", "/demo/scan", m.DemoScan, params=params)


def decode_points(points: PointsLike) -> Call:
    return _with_points("POST", "/points/decode", m.DecodedPoints, points, {})


def _if_match(if_match: str | None) -> dict[str, str]:
    """An ETag as the server gives it (ModelInfo.etag, quoted) or "*" (the model must exist)."""
    return {} if if_match is None else {"If-Match": if_match}


def add_model(
    points: PointsLike,
    cad_id: str,
    category: str,
    symmetry_classes: int | None,
    source: str | None,
    if_match: str | None = None,
    idempotency_key: str | None = None,
) -> Call:
    fields = _given(cad_id=cad_id, category=category, symmetry_classes=symmetry_classes)
    fields.update(_given(source=source))
    call = _with_points("POST", "/models", m.ModelWritten, points, fields)
    key = idempotency_key if idempotency_key is not None else str(uuid.uuid4())
    return replace(call, headers={IDEMPOTENCY_HEADER: key, **_if_match(if_match)})


def delete_model(cad_id: str, category: str | None, if_match: str | None = None) -> Call:
    params = _given(category=category)
    return Call("DELETE", _model_path(cad_id), None, params=params, headers=_if_match(if_match))


def health() -> Call:
    return Call("GET", "/health", m.Health)


def ready() -> Call:
    return Call("GET", "/ready", m.Ready)


def version() -> Call:
    return Call("GET", "/version", m.Version)


def refuse_over_limits(call: Call, request: httpx.Request, limits: m.Limits) -> None:
    """RequestTooLargeError when the request is over one of the server's limits: a cloud with
    more than max_points points, a batch of more than max_batch objects, a body of more than
    max_body_bytes bytes (as the server counts them: its Content-Length)."""
    where = f"{call.method} {call.path}"
    for count in call.counts:
        if count > limits.max_points:
            raise RequestTooLargeError(
                f"{where}: a cloud of {count:,} points; the server takes at most "
                f"{limits.max_points:,} (max_points in GET /version); not sent",
                "max_points", count, limits.max_points,
            )  # fmt: skip
    if call.objects is not None and call.objects > limits.max_batch:
        raise RequestTooLargeError(
            f"{where}: a batch of {call.objects} objects; the server takes at most "
            f"{limits.max_batch} (max_batch in GET /version); not sent",
            "max_batch", call.objects, limits.max_batch,
        )  # fmt: skip
    size = int(request.headers.get("content-length", 0))
    if size > limits.max_body_bytes:
        raise RequestTooLargeError(
            f"{where}: a body of {size:,} bytes; the server takes at most "
            f"{limits.max_body_bytes:,} (max_body_bytes in GET /version); not sent",
            "max_body_bytes", size, limits.max_body_bytes,
        )  # fmt: skip


def _check_deadline(deadline: float | None) -> None:
    if deadline is not None and not deadline >= 0:  # NaN too
        raise ValueError(f"deadline must be seconds >= 0 or None; got {deadline}")


class BaseClient:
    def __init__(
        self,
        *,
        base_url: str | None,
        api_key: str | None,
        timeout: Timeout,
        max_retries: int | None,
        check_limits: bool = True,
        deadline: float | None = DEFAULT_DEADLINE,
    ) -> None:
        if max_retries is not None and max_retries < 0:
            raise ValueError(f"max_retries must be >= 0; got {max_retries}")
        _check_deadline(deadline)
        if deadline is None and max_retries is None:
            raise ValueError("deadline=None needs a max_retries: else a failure is retried forever")
        base_url = base_url or os.environ.get("CORSAIR_BASE_URL") or DEFAULT_BASE_URL
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key if api_key is not None else os.environ.get("CORSAIR_API_KEY")
        self.timeout = timeout
        self.max_retries = max_retries
        self.deadline = deadline
        self.check_limits = check_limits
        # The server's limits, read from GET /version by the first call that sends a body they
        # bound; _limits_read once an answer settled them (None: the server publishes none).
        self._limits: m.Limits | None = None
        self._limits_read = not check_limits

    def __repr__(self) -> str:
        return f"{type(self).__name__}(base_url={self.base_url!r})"  # never the key

    def _request(
        self, http: httpx.Client | httpx.AsyncClient, call: Call, timeout: Timeout | None
    ) -> httpx.Request:
        headers = {"Accept": "application/json", "User-Agent": f"corsair-client/{VERSION}"}
        if self.api_key:
            headers["X-API-Key"] = self.api_key
        headers.update(call.headers or {})
        return http.build_request(
            call.method,
            self.base_url + call.path,
            params=call.params,
            json=call.json,
            data=call.form,
            files={"file": call.file} if call.file else None,
            headers=headers,
            timeout=self.timeout if timeout is None else timeout,
        )

    def _note_limits(self, response: httpx.Response | None) -> m.Limits | None:
        """Keep the limits of a GET /version answer. No answer or a 5xx (a transient fault)
        settles nothing, so the next call asks again; any other answer settles them: its
        `limits`, or none (an older server; a 401 or 403: the key is the request's problem)."""
        if response is None or response.status_code >= 500 or response.status_code == 429:
            return None
        self._limits_read = True
        if response.is_success:
            try:
                raw = json.loads(response.content).get("limits")
                self._limits = None if raw is None else m.Limits.model_validate(raw)
            except (ValueError, AttributeError):
                self._limits = None
        return self._limits

    def _start(self, deadline: float | None) -> tuple[float, float]:
        """A call's start and the monotonic time past which it starts no retry (inf: none);
        `deadline` is the call's own, None for the client's."""
        _check_deadline(deadline)
        seconds = self.deadline if deadline is None else deadline
        now = monotonic()
        return now, float("inf") if seconds is None else now + seconds

    def _retry_request(
        self,
        http: httpx.Client | httpx.AsyncClient,
        call: Call,
        timeout: Timeout | None,
        started: float,
    ) -> httpx.Request:
        """The request of a retry, built afresh (a body resends whole). It says how long the
        call has been trying (X-Corsair-Waited, seconds), so that the service's queue admits
        it before requests that arrived after its first try."""
        request = self._request(http, call, timeout)
        request.headers[WAITED_HEADER] = f"{max(monotonic() - started, 0.0):.3f}"
        return request

    def _retry_delay(
        self, retry: int, response: httpx.Response | None, deadline_at: float = float("inf")
    ) -> float | None:
        """Seconds before the next try, or None when this outcome is final: a success, an
        answer not worth another try, max_retries spent, or the deadline reached (or nearer
        than the server's Retry-After)."""
        if self.max_retries is not None and retry >= self.max_retries:
            return None
        if response is not None and not (response.is_error and should_retry(response.status_code)):
            return None
        delay, earliest = retry_delay(
            retry, response.headers.get("retry-after") if response else None
        )
        left = deadline_at - monotonic()
        why = f"status {response.status_code}" if response is not None else "no answer"
        if left <= 0 or earliest > left:
            log.info("corsair: %s; deadline reached after %d retries, giving up", why, retry)
            return None
        delay = min(delay, left)
        of = "" if self.max_retries is None else f" of {self.max_retries}"
        log.info("corsair: %s; retry %d%s in %.2f s (%.1f s left)", why, retry + 1, of, delay, left)
        return delay

    @staticmethod
    def _parse(call: Call, response: httpx.Response) -> Any:
        if response.is_error:
            raise status_error(response)
        if call.model is None:
            return None
        try:
            return call.model.model_validate_json(response.content)
        except ValidationError as exc:
            raise ResponseValidationError(
                f"{call.method} {call.path}: the answer does not match {call.model.__name__}: {exc}"
            ) from None
