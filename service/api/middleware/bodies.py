"""Request bodies: the 413 of one over the limit, and the lingering close that lets a client which
writes its whole body before reading still read an answer sent early."""

import asyncio

from starlette.datastructures import Headers, MutableHeaders
from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api import context
from service.api.errors import error_response
from service.api.metrics import Metrics


class LingeringClose:
    """nginx's lingering close. An answer given before the request body was read in full (a 413
    from Content-Length, a 401, a 503 overloaded, a 422 for a content type) goes out at once,
    with `Connection: close`; then the rest of the body is read and discarded, for at most
    `seconds` and `max_bytes`, before the response ends and the server closes the connection.

    Closing a socket with unread bytes in it makes the kernel send a reset, which discards the
    answer the client has not read yet. uvicorn closes at once a connection it does not keep
    alive (the client sent `Connection: close`, as urllib does), so a client that writes its
    whole body before it reads saw "connection reset" instead of the 413, and retried.
    A client that sent `Expect: 100-continue` and was answered before it got the 100 does not
    send the body, so nothing is read then.
    """

    def __init__(self, app: ASGIApp, seconds: float, max_bytes: int) -> None:
        self.app, self.seconds, self.max_bytes = app, seconds, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        off = self.seconds <= 0 or self.max_bytes <= 0
        if scope["type"] != "http" or off or not _has_body(scope):
            return await self.app(scope, receive, send)
        body_done = asked = False  # the whole body was received / the app asked for any of it
        held = False  # the response's end, held back until the rest of the body is read

        async def receive_tracked() -> Message:
            nonlocal body_done, asked
            asked = True
            message = await receive()
            if message["type"] != "http.request" or not message.get("more_body", False):
                body_done = True
            return message

        async def send_lingering(message: Message) -> None:
            nonlocal held
            last = message["type"] == "http.response.body" and not message.get("more_body")
            if message["type"] == "http.response.start" and not body_done:
                MutableHeaders(scope=message)["Connection"] = "close"
            elif last and not body_done:
                held = True
                message = {**message, "more_body": True}  # the answer's bytes go out now
            await send(message)

        await self.app(scope, receive_tracked, send_lingering)
        if not held:
            return
        expect = Headers(scope=scope).get("expect", "").lower()
        if asked or expect != "100-continue":
            await self._discard_rest(receive)
        await send({"type": "http.response.body", "body": b"", "more_body": False})

    async def _discard_rest(self, receive: Receive) -> None:
        loop = asyncio.get_running_loop()
        deadline, read = loop.time() + self.seconds, 0
        while read < self.max_bytes:
            left = deadline - loop.time()
            if left <= 0:
                break
            try:
                message = await asyncio.wait_for(receive(), left)
            except asyncio.TimeoutError:
                break
            if message["type"] != "http.request":
                break
            read += len(message.get("body", b""))
            if not message.get("more_body", False):
                break
        context.annotate(discarded_bytes=read)


def _has_body(scope: Scope) -> bool:
    headers = Headers(scope=scope)
    return "transfer-encoding" in headers or (_content_length(scope) or 0) > 0


class BodyLimit:
    """413 payload_too_large for a body over `max_bytes`: at once when Content-Length says so,
    else as soon as the bytes received pass the limit (the app never gets more of a chunked
    body; LingeringClose then discards the rest)."""

    def __init__(self, app: ASGIApp, max_bytes: int, metrics: Metrics) -> None:
        self.app, self.max_bytes, self.metrics = app, max_bytes, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        message = f"the request body is larger than the limit of {self.max_bytes:,} bytes"
        declared = _content_length(scope)
        if declared is not None and declared > self.max_bytes:
            self._refused()
            response = error_response(413, "payload_too_large", message)
            return await response(scope, receive, send)
        received = 0

        async def receive_counted() -> Message:
            nonlocal received
            event = await receive()
            if event["type"] == "http.request":
                received += len(event.get("body", b""))
                if received > self.max_bytes:
                    self._refused()
                    # FastAPI re-raises an HTTPException met while reading the body, and the
                    # handler in service/api/errors.py turns 413 into payload_too_large.
                    raise HTTPException(413, message)
            return event

        await self.app(scope, receive_counted, send)

    def _refused(self) -> None:
        self.metrics.reject("payload_too_large")
        context.annotate(outcome="payload_too_large")


def _content_length(scope: Scope) -> int | None:
    try:
        return int(Headers(scope=scope)["content-length"])
    except (KeyError, ValueError):
        return None
