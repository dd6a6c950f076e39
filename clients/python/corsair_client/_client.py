"""The synchronous client. AsyncCorsairClient (_async_client.py) mirrors it method for method."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from time import sleep
from typing import Any

import httpx

from corsair_client import _base as calls
from corsair_client import _models as m
from corsair_client._base import (
    DEFAULT_TIMEOUT,
    BaseClient,
    Call,
    Scale,
    Timeout,
    refuse_over_limits,
)
from corsair_client._errors import transport_error
from corsair_client._points import PointsLike
from corsair_client._retry import DEFAULT_DEADLINE, DEFAULT_MAX_RETRIES


class CorsairClient(BaseClient):
    """A client of one corsair server.

    base_url and api_key default to CORSAIR_BASE_URL / CORSAIR_API_KEY, then to
    http://127.0.0.1:8000 and no key. `timeout` (seconds or an httpx.Timeout) applies to every
    request, with a per-call `timeout=` override. Failures worth another try (408, 429, 5xx,
    503 overloaded, no answer; never a 413) are retried with jittered exponential backoff that
    honours Retry-After, for up to `deadline` seconds from the call's start (30 s; a per-call
    `deadline=` overrides it; None: no time bound) and, when `max_retries` is set, at most that
    many times: whichever runs out first (corsair_client._retry).
    With `check_limits` (the default) the first call that sends points reads the server's
    limits from GET /version, once, and a request over them raises RequestTooLargeError
    without being sent. Pass `http_client` to use your own httpx.Client (proxies, TLS, ...): it
    is not closed by close().

        with CorsairClient(base_url="http://robot-server:8000") as corsair:
            pose = corsair.register(xyz, "chair", seed=0)
            print(pose.cad_id, pose.R, pose.p)   # query ≈ R @ cad_point + p
    """

    def __init__(
        self,
        *,
        base_url: str | None = None,
        api_key: str | None = None,
        timeout: Timeout = DEFAULT_TIMEOUT,
        deadline: float | None = DEFAULT_DEADLINE,
        max_retries: int | None = DEFAULT_MAX_RETRIES,
        check_limits: bool = True,
        http_client: httpx.Client | None = None,
    ) -> None:
        super().__init__(
            base_url=base_url,
            api_key=api_key,
            timeout=timeout,
            max_retries=max_retries,
            check_limits=check_limits,
            deadline=deadline,
        )
        self._owns_http = http_client is None
        self._http = http_client if http_client is not None else httpx.Client()

    def _send(self, call: Call, timeout: Timeout | None, deadline: float | None = None) -> Any:
        started, deadline_at = self._start(deadline)
        request = self._request(self._http, call, timeout)
        if call.limited:
            limits = self._server_limits(timeout)
            if limits is not None:
                refuse_over_limits(call, request, limits)
        retry = 0
        while True:
            try:
                response = self._http.send(request)
            except httpx.TransportError as exc:
                delay = self._retry_delay(retry, None, deadline_at)
                if delay is None:
                    raise transport_error(exc, request) from exc
            else:
                delay = self._retry_delay(retry, response, deadline_at)
                if delay is None:
                    return self._parse(call, response)
            sleep(delay)
            retry += 1
            request = self._retry_request(self._http, call, timeout, started)

    def _server_limits(self, timeout: Timeout | None) -> m.Limits | None:
        """The server's limits from GET /version, read once (one try, no retries: a failure
        leaves them unknown for this call and asks again on the next)."""
        if self._limits_read:
            return self._limits
        try:
            response = self._http.send(self._request(self._http, calls.version(), timeout))
        except httpx.TransportError:
            return None
        return self._note_limits(response)

    def retrieve(
        self,
        points: PointsLike,
        category: str | None = None,
        *,
        k: int | None = None,
        candidates: Sequence[str] | None = None,
        up: Sequence[float] | None = None,
        scale: Scale | None = None,
        scale_range: tuple[float, float] | None = None,
        timeout: Timeout | None = None,
        deadline: float | None = None,
    ) -> m.RetrieveResponse:
        """The k CAD models of `category` most similar to `points`, best first. Without a
        category, every category is searched and the best-fitting one answers (the answer's
        `category` and `category_choice` say which).

        points: an (N, 3) array (sent as base64 float32), nested lists, an Open3D point cloud,
        or a file path (uploaded). candidates: restrict the search to these cad_ids. up: the
        gravity-up direction in the query frame (the re-ranking then aligns models upright).
        scale="estimate": each hit's size in the query is searched too, within scale_range
        (lo, hi), relative to the catalog model (server default (0.5, 2)); `scale` of each hit
        says it, None with scale fixed (the server's default)."""
        call = calls.retrieve(points, category, k, candidates, up, scale, scale_range)
        return self._send(call, timeout, deadline)

    def register(
        self,
        points: PointsLike,
        category: str | None = None,
        *,
        cad_id: str | None = None,
        top_k: int | None = None,
        seed: int | None = None,
        up: Sequence[float] | None = None,
        symmetry_classes: int | None = None,
        refine: bool | None = None,
        candidates: Sequence[str] | None = None,
        time_budget_ms: float | None = None,
        scale: Scale | None = None,
        scale_range: tuple[float, float] | None = None,
        timeout: Timeout | None = None,
        deadline: float | None = None,
    ) -> m.RegisterResponse:
        """Retrieve (unless cad_id is given) and register: the CAD model's pose in the query
        frame, `query ≈ R @ cad_point + p`. None leaves an option to the server's default;
        no category: cad_id's, else the best-fitting one (`category_choice`).

        scale="estimate": the model's size s in the query is estimated too, within scale_range
        (lo, hi), relative to the catalog model (server default (0.5, 2)); the answer is then
        `query ≈ s * R @ cad_point + p` with R still a rotation, T = [[s R, p], [0, 1]], and
        `s` on the answer, its other_poses and alternatives. Fixed (the server's default): s = 1.
        scale_range without scale="estimate" is a BadRequestError (422).

        A registration that finds no pose is no exception: status FAILED, R/p/T None."""
        options = dict(
            cad_id=cad_id, top_k=top_k, seed=seed, up=up, symmetry_classes=symmetry_classes,
            refine=refine, candidates=candidates, time_budget_ms=time_budget_ms, scale=scale,
            scale_range=scale_range,
        )  # fmt: skip
        return self._send(calls.register(points, category, options), timeout, deadline)

    def register_batch(
        self,
        objects: Sequence[Mapping[str, Any]],
        *,
        timeout: Timeout | None = None,
        deadline: float | None = None,
    ) -> m.RegisterBatchResponse:
        """Register the objects of one frame in one request; each object is a dict with
        `points`, `category` and any register() option. Points may not be file paths here."""
        return self._send(calls.register_batch(objects), timeout, deadline)

    def list_models(
        self,
        category: str | None = None,
        *,
        offset: int = 0,
        limit: int = 100,
        timeout: Timeout | None = None,
        deadline: float | None = None,
    ) -> m.ModelList:
        """One page of the CAD library, ordered by category, then cad_id (limit <= 1000)."""
        return self._send(calls.list_models(category, offset, limit), timeout, deadline)

    def get_model(
        self,
        cad_id: str,
        *,
        category: str | None = None,
        timeout: Timeout | None = None,
        deadline: float | None = None,
    ) -> m.ModelInfo:
        """One model; ConflictError when the cad_id is in several categories and none is given."""
        return self._send(calls.get_model(cad_id, category), timeout, deadline)

    def add_model(
        self,
        path_or_points: PointsLike,
        cad_id: str,
        category: str,
        *,
        symmetry_classes: int | None = None,
        source: str | None = None,
        if_match: str | None = None,
        idempotency_key: str | None = None,
        timeout: Timeout | None = None,
        deadline: float | None = None,
    ) -> m.ModelWritten:
        """Add a CAD model, or replace the model of that cad_id (`result` says which).

        path_or_points: a mesh or point-cloud file (uploaded) or points as for retrieve().
        if_match: write only over this ETag (`ModelInfo.etag`) or, "*", an existing model;
        else PreconditionFailedError. idempotency_key: sent on every try (default: a fresh
        uuid4 per call), so a retry of an upload that landed gets its answer, not a rewrite."""
        call = calls.add_model(
            path_or_points, cad_id, category, symmetry_classes, source, if_match, idempotency_key
        )
        return self._send(call, timeout, deadline)

    def delete_model(
        self,
        cad_id: str,
        *,
        category: str | None = None,
        if_match: str | None = None,
        timeout: Timeout | None = None,
        deadline: float | None = None,
    ) -> None:
        """Remove a model; the last model of a category takes the category with it.
        if_match: as for add_model (PreconditionFailedError when the model has moved on)."""
        self._send(calls.delete_model(cad_id, category, if_match), timeout, deadline)

    def get_model_points(
        self,
        cad_id: str,
        *,
        category: str | None = None,
        max_points: int | None = None,
        timeout: Timeout | None = None,
        deadline: float | None = None,
    ) -> m.ModelPoints:
        """A model's stored points (every k-th, at most max_points; the server's default 2048),
        in its own frame and query units: `s * R @ points.T + p` (`T[:3, :3] @ points.T + p`)
        draws it over a registered query, s = 1 unless its scale was estimated."""
        call = calls.get_model_points(cad_id, category, max_points)
        return self._send(call, timeout, deadline)

    def demo_scan(
        self,
        *,
        category: str | None = None,
        cad_id: str | None = None,
        partial: bool = False,
        seed: int = 0,
        n_points: int | None = None,
        scale: float | None = None,
        timeout: Timeout | None = None,
        deadline: float | None = None,
    ) -> m.DemoScan:
        """A catalog model (cad_id, else one drawn from `seed`, of `category`, else one drawn)
        as a sensor would see it under a random pose, with that pose:
        `scan.points ≈ s * R @ cad + p`. partial: only the side seen from a random viewpoint.
        n_points: at most this many (the server's default 5000). scale: the model resized by it
        before it is posed (0.1 to 10; default 1), so s = scale: the truth that
        register(..., scale="estimate") should recover. One seed, one scan."""
        call = calls.demo_scan(category, cad_id, partial, seed, n_points, scale)
        return self._send(call, timeout, deadline)

    def decode_points(
        self,
        path_or_points: PointsLike,
        *,
        timeout: Timeout | None = None,
        deadline: float | None = None,
    ) -> m.DecodedPoints:
        """The cloud exactly as register() and retrieve() read it, validated: a file (uploaded; a
        mesh sampled as they sample it) or points as for retrieve(). Its errors are theirs."""
        return self._send(calls.decode_points(path_or_points), timeout, deadline)

    def health(self, *, timeout: Timeout | None = None, deadline: float | None = None) -> m.Health:
        return self._send(calls.health(), timeout, deadline)

    def ready(self, *, timeout: Timeout | None = None, deadline: float | None = None) -> m.Ready:
        """Ready, or OverloadedError (503 not_ready) once the retries are spent."""
        return self._send(calls.ready(), timeout, deadline)

    def version(
        self, *, timeout: Timeout | None = None, deadline: float | None = None
    ) -> m.Version:
        return self._send(calls.version(), timeout, deadline)

    def close(self) -> None:
        if self._owns_http:
            self._http.close()

    def __enter__(self) -> CorsairClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
