"""Request body size limit (``PRECODER_MAX_BODY_BYTES``), as a pure ASGI middleware.

A body is refused with 413 before the application sees it: at once when its
``Content-Length`` exceeds the limit, or as soon as the bytes received
(chunked uploads) do. The body is buffered here, so the application then
reads it from memory.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import BodyTooLarge, error_response


class BodySizeLimitMiddleware:
    """Answer 413 (CONTRACT.md error shape) to request bodies over ``max_body_bytes``."""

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
