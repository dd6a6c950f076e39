"""Exceptions: one class per HTTP status family, transport failures apart.

CorsairError
├── APIStatusError            the server answered with an error body
│   ├── BadRequestError       400, 422 (invalid_point_cloud, invalid_request, unreadable_file)
│   ├── UnauthorizedError     401
│   ├── ForbiddenError        403
│   ├── NotFoundError         404 (unknown_category, unknown_model, not_found)
│   ├── ConflictError         409
│   ├── PreconditionFailedError 412 (precondition_failed: If-Match names another version)
│   ├── PayloadTooLargeError  413 (too_many_points, payload_too_large)
│   ├── OverloadedError       429, 503 (overloaded, not_ready)
│   └── ServerError           other 5xx
├── RequestTooLargeError      refused before sending: over the server's published limits
├── ResponseValidationError   a success answer that does not parse
└── APIConnectionError        no answer: refused, reset, DNS, ...
    └── APITimeoutError       no answer in time
"""

from __future__ import annotations

import httpx
from pydantic import ValidationError

from corsair_client._models import ErrorBody


class CorsairError(Exception):
    """Base class of every error this package raises on purpose."""


class APIStatusError(CorsairError):
    """An error answer. `type` is the machine-readable kind (e.g. "unknown_model"), `message`
    the server's explanation, `request_id` the id to quote when reporting it."""

    def __init__(self, response: httpx.Response, type: str, message: str, request_id: str) -> None:
        super().__init__(f"{response.status_code} {type}: {message} (request_id={request_id})")
        self.response = response
        self.status_code = response.status_code
        self.type = type
        self.message = message
        self.request_id = request_id


class BadRequestError(APIStatusError):
    pass


class UnauthorizedError(APIStatusError):
    pass


class ForbiddenError(APIStatusError):
    pass


class NotFoundError(APIStatusError):
    pass


class ConflictError(APIStatusError):
    pass


class PreconditionFailedError(APIStatusError):
    """A write's if_match is not the model's current ETag (or the model is absent): someone
    else wrote it since it was read. Read it again (get_model) and decide."""


class PayloadTooLargeError(APIStatusError):
    pass


class OverloadedError(APIStatusError):
    """The server is busy (overloaded) or still loading (not_ready); try again later."""


class ServerError(APIStatusError):
    pass


class RequestTooLargeError(CorsairError):
    """A request the client did not send because it is over a limit the server publishes in
    GET /version: `limit` is its name (max_points, max_body_bytes or max_batch), `value` what
    the request has, `maximum` what the server takes. The server would answer 413 (422 for
    max_batch)."""

    def __init__(self, message: str, limit: str, value: int, maximum: int) -> None:
        super().__init__(message)
        self.limit, self.value, self.maximum = limit, value, maximum


class ResponseValidationError(CorsairError):
    """A success answer that does not parse into this package's models (a version skew?)."""


class APIConnectionError(CorsairError):
    """The request got no answer (connection refused or reset, name not resolved, ...)."""

    def __init__(self, request: httpx.Request, message: str = "connection error") -> None:
        super().__init__(f"{message}: {request.method} {request.url}")
        self.request = request


class APITimeoutError(APIConnectionError):
    def __init__(self, request: httpx.Request) -> None:
        super().__init__(request, "request timed out")


STATUS_ERRORS: dict[int, type[APIStatusError]] = {
    400: BadRequestError,
    401: UnauthorizedError,
    403: ForbiddenError,
    404: NotFoundError,
    409: ConflictError,
    412: PreconditionFailedError,
    413: PayloadTooLargeError,
    422: BadRequestError,
    429: OverloadedError,
    503: OverloadedError,
}


def status_error(response: httpx.Response) -> APIStatusError:
    """The exception for an error answer, read from the service's one error body
    `{"error": {"type", "message", "request_id"}}`; a body of another shape (a proxy's HTML
    page, say) gives type "http_error" and the start of its text."""
    request_id = response.headers.get("x-request-id", "")
    try:
        detail = ErrorBody.model_validate_json(response.content).error
        kind, message, request_id = detail.type, detail.message, detail.request_id or request_id
    except ValidationError:
        kind, message = "http_error", response.text[:200] or response.reason_phrase
    default = ServerError if response.status_code >= 500 else APIStatusError
    cls = STATUS_ERRORS.get(response.status_code, default)
    return cls(response, kind, message, request_id)


def transport_error(exc: httpx.TransportError, request: httpx.Request) -> APIConnectionError:
    if isinstance(exc, httpx.TimeoutException):
        return APITimeoutError(request)
    return APIConnectionError(request, f"connection error ({type(exc).__name__}: {exc})")
