"""Request limits: sizes (``PRECODER_MAX_BODY_BYTES``, ``..._HEADER_BYTES``) and read time.

- :class:`BodySizeLimitMiddleware`, a pure ASGI middleware: a body is refused
  with 413 before the application sees it, at once when its ``Content-Length``
  exceeds the limit, or as soon as the bytes received (chunked uploads) do. The
  body is buffered here, so the application then reads it from memory.
- :class:`HeaderLimitedHttpToolsProtocol`, uvicorn's httptools protocol with a
  cap on the request line plus headers (uvicorn's own ``h11_max_incomplete_event_size``
  setting, which its httptools protocol ignores: there, a 10 MB header was
  buffered and served). Past the cap the connection gets 431 in the API's
  error shape and is closed, before the application runs.
- Read time: a head must arrive whole within ``PRECODER_READ_TIMEOUT_S`` of its
  first byte (the first request's: of the connection), a body within it of the
  end of its head; else 408 ``request_timeout`` and the connection closed.
  uvicorn's keep-alive timeout ends as soon as a byte arrives, so without this
  a client sending a header byte every few seconds held its connection (and a
  descriptor) for ever. The head's clock is the protocol's (set for the worker
  by :func:`configure`, from the app factory), the body's the middleware's.
"""

from __future__ import annotations

import asyncio
import math
from http import HTTPStatus
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from service.errors import (
    ApiError,
    BodyTooLarge,
    HeadersTooLarge,
    RequestTimeout,
    ServerOverloaded,
    error_body,
    error_response,
)

#: The head's read timeout of this worker's connections, s (:func:`configure`).
_read_timeout_s = 10.0


def configure(read_timeout_s: float) -> None:
    """Set the read timeout of the request heads this worker process reads, seconds."""
    global _read_timeout_s
    if not (math.isfinite(read_timeout_s) and read_timeout_s > 0):
        raise ValueError(f"read_timeout_s must be finite and > 0, got {read_timeout_s!r}")
    _read_timeout_s = float(read_timeout_s)


async def _answer_and_close(
    scope: Scope, receive: Receive, send: Send, error: type[ApiError], message: str
) -> None:
    """Send ``error``'s status and code with ``message`` (the API's shape); close after."""
    response = error_response(error.status, error.code, message, {"Connection": "close"})
    await response(scope, receive, send)


class BodySizeLimitMiddleware:
    """Answer 413 (the API's error shape, docs/api.md) to request bodies over ``max_body_bytes``."""

    def __init__(self, app: ASGIApp, max_body_bytes: int, read_timeout_s: float = 10.0) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.read_timeout_s = read_timeout_s

    async def _refuse(self, scope: Scope, receive: Receive, send: Send, size: str) -> None:
        message = (
            f"request body of {size} bytes exceeds the limit of {self.max_body_bytes} bytes "
            f"(PRECODER_MAX_BODY_BYTES); send fewer users per batch"
        )
        await _answer_and_close(scope, receive, send, BodyTooLarge, message)

    async def _too_slow(self, scope: Scope, receive: Receive, send: Send, received: int) -> None:
        message = (
            f"the request body did not arrive within {self.read_timeout_s:g} s "
            f"(PRECODER_READ_TIMEOUT_S; {received} bytes received)"
        )
        await _answer_and_close(scope, receive, send, RequestTimeout, message)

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
        deadline = asyncio.get_running_loop().time() + self.read_timeout_s
        while True:
            try:
                async with asyncio.timeout_at(deadline):
                    message = await receive()
            except TimeoutError:
                await self._too_slow(scope, receive, send, received)
                return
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
        self._read_timeout_s = _read_timeout_s
        self._head_timer: asyncio.TimerHandle | None = None
        self._began = False  # a request's first bytes are parsed, its head is not complete

    def connection_made(self, transport: Any) -> None:  # type: ignore[override]
        """Start the first request's head clock with the connection."""
        super().connection_made(transport)
        self._start_head_clock()

    def connection_lost(self, exc: Exception | None) -> None:
        """Stop the head clock."""
        self._stop_head_clock()
        super().connection_lost(exc)

    def _start_head_clock(self) -> None:
        self._stop_head_clock()
        self._head_timer = self.loop.call_later(self._read_timeout_s, self._head_too_slow)

    def _stop_head_clock(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_too_slow(self) -> None:
        self._head_timer = None
        if not self._in_head or self._refused or self.transport.is_closing():
            return
        if not self._began and not self._head_bytes:
            # A connection that never sent a byte: nothing to answer (a request between two
            # is uvicorn's keep-alive timeout's case).
            self._refused = True
            self.transport.close()
            return
        self._refuse(
            RequestTimeout,
            f"the request line and headers did not arrive within {self._read_timeout_s:g} s "
            f"(PRECODER_READ_TIMEOUT_S)",
        )

    def on_message_begin(self) -> None:
        """Start counting the new request's head (and its clock)."""
        super().on_message_begin()
        self._in_head = True
        self._began = True
        self._head_bytes = 0
        if self._head_timer is None:
            self._start_head_clock()

    def on_headers_complete(self) -> None:
        """Refuse the request if its head is over the limit or the worker is full, else run it."""
        self._in_head = False
        self._began = False
        self._stop_head_clock()
        size = len(self.url) + sum(len(name) + len(value) + 4 for name, value in self.headers)
        if size > self._max_head_bytes:
            self._refuse_head()
            return
        limit = self.limit_concurrency
        if limit is not None and (len(self.connections) >= limit or len(self.tasks) >= limit):
            # uvicorn's own answer here is a plain-text 503 without Retry-After.
            self._refuse(
                ServerOverloaded,
                f"this worker holds its limit of {limit} connections or requests "
                f"(PRECODER_LIMIT_CONCURRENCY): retry, or spread the load over more workers",
                retry_after_s=1,
            )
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
        self._refuse(
            HeadersTooLarge,
            f"request line and headers exceed the limit of {self._max_head_bytes} bytes "
            f"(PRECODER_MAX_HEADER_BYTES)",
        )

    def _refuse(
        self, error: type[ApiError], message: str, retry_after_s: int | None = None
    ) -> None:
        """Answer ``error`` in the API's error shape and close, before the app runs."""
        self._refused = True
        self._stop_head_clock()
        if self.transport.is_closing():
            return
        if self.cycle is not None and not self.cycle.response_complete:
            # A pipelined answer is still being written: no room for ours, just hang up.
            self.transport.close()
            return
        body = error_body(error.code, message)
        retry = "" if retry_after_s is None else f"retry-after: {retry_after_s}\r\n"
        head = (
            f"HTTP/1.1 {error.status} {HTTPStatus(error.status).phrase}\r\n"
            f"content-type: application/json\r\ncontent-length: {len(body)}\r\n"
            f"{retry}connection: close\r\n\r\n"
        )
        self.transport.write(head.encode("ascii") + body)
        self.transport.close()
