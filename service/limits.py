"""Request size limits: the body (``PRECODER_MAX_BODY_BYTES``) and the head (``..._HEADER_BYTES``).

- :class:`BodySizeLimitMiddleware`, a pure ASGI middleware: a body is refused
  with 413 before the application sees it, at once when its ``Content-Length``
  exceeds the limit, or as soon as the bytes received (chunked uploads) do. The
  body is buffered here, so the application then reads it from memory.
- :class:`HeaderLimitedHttpToolsProtocol`, uvicorn's httptools protocol with a
  cap on the request line plus headers (uvicorn's own ``h11_max_incomplete_event_size``
  setting, which its httptools protocol ignores: there, a 10 MB header was
  buffered and served). Past the cap the connection gets 431 in the API's
  error shape and is closed, before the application runs.
"""

from __future__ import annotations

from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from service.errors import BodyTooLarge, HeadersTooLarge, error_body, error_response


class BodySizeLimitMiddleware:
    """Answer 413 (the API's error shape, docs/api.md) to request bodies over ``max_body_bytes``."""

    def __init__(self, app: ASGIApp, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def _refuse(self, scope: Scope, receive: Receive, send: Send, size: str) -> None:
        message = (
            f"request body of {size} bytes exceeds the limit of {self.max_body_bytes} bytes "
            f"(PRECODER_MAX_BODY_BYTES); send fewer users per batch"
        )
        response = error_response(
            BodyTooLarge.status, BodyTooLarge.code, message, {"Connection": "close"}
        )
        await response(scope, receive, send)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Buffer the body up to the limit, then run the application on it."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = -1
                if declared > self.max_body_bytes:
                    await self._refuse(scope, receive, send, str(declared))
                    return
        chunks: list[bytes] = []
        received = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                # Client went away before sending its body: let the app see the disconnect.
                first: list[Message] = [message]
                break
            body = message.get("body", b"")
            received += len(body)
            if received > self.max_body_bytes:
                await self._refuse(scope, receive, send, f"more than {self.max_body_bytes}")
                return
            chunks.append(body)
            if not message.get("more_body", False):
                first = [{"type": "http.request", "body": b"".join(chunks), "more_body": False}]
                break

        async def replay() -> Message:
            if first:
                return first.pop()
            return await receive()

        await self.app(scope, replay, send)


class HeaderLimitedHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol, answering 431 to a request head over the limit.

    The limit is the uvicorn config's ``h11_max_incomplete_event_size``
    (``python -m service`` sets it from ``PRECODER_MAX_HEADER_BYTES``); the head's
    size is its target plus every header's name and value (4 bytes each for the
    separators). A head is refused when complete if over the limit, and while it
    still arrives as soon as the bytes received for it exceed the limit, so a
    10 MB header is never buffered whole. The body is not counted (it has its own
    limit).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._max_head_bytes: int = self.config.h11_max_incomplete_event_size
        self._in_head = True
        self._head_bytes = 0
        self._refused = False

    def on_message_begin(self) -> None:
        """Start counting the new request's head."""
        super().on_message_begin()
        self._in_head = True
        self._head_bytes = 0

    def on_headers_complete(self) -> None:
        """Refuse the request if its head is over the limit, else run it."""
        self._in_head = False
        size = len(self.url) + sum(len(name) + len(value) + 4 for name, value in self.headers)
        if size > self._max_head_bytes:
            self._refuse_head()
            return
        super().on_headers_complete()

    def on_body(self, body: bytes) -> None:
        """Drop the body of a refused request; pass any other on."""
        if not self._refused:
            super().on_body(body)

    def on_message_complete(self) -> None:
        """Ignore the end of a refused request."""
        if not self._refused:
            super().on_message_complete()

    def data_received(self, data: bytes) -> None:
        """Feed ``data`` to the parser; refuse a head still incomplete past the limit."""
        if self._refused:
            return
        if self._in_head:
            self._head_bytes += len(data)
        super().data_received(data)
        if self._in_head and self._head_bytes > self._max_head_bytes:
            self._refuse_head()

    def _refuse_head(self) -> None:
        self._refused = True
        if self.transport.is_closing():
            return
        if self.cycle is not None and not self.cycle.response_complete:
            # A pipelined answer is still being written: no room for ours, just hang up.
            self.transport.close()
            return
        body = error_body(
            HeadersTooLarge.code,
            f"request line and headers exceed the limit of {self._max_head_bytes} bytes "
            f"(PRECODER_MAX_HEADER_BYTES)",
        )
        head = (
            f"HTTP/1.1 {HeadersTooLarge.status} Request Header Fields Too Large\r\n"
            f"content-type: application/json\r\ncontent-length: {len(body)}\r\n"
            f"connection: close\r\n\r\n"
        )
        self.transport.write(head.encode("ascii") + body)
        self.transport.close()
