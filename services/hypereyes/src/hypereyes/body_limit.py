"""An ASGI middleware that refuses request bodies over a size limit with a 413."""

import json
from collections.abc import Callable

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send


class BodyTooLarge(HTTPException):
    """An HTTPException, so that frameworks reading the body pass it through as a 413."""

    def __init__(self, max_bytes: int) -> None:
        super().__init__(413, f"the request body is over the limit of {max_bytes:,} bytes")


class BodySizeLimit:
    """Checks `Content-Length` up front and counts streamed (chunked) bodies as they arrive,
    so an oversized body is refused before it is buffered whole."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        max_bytes: int,
        error_body: Callable[[str, int, str], dict[str, object]] | None = None,
    ) -> None:
        """`error_body(path, status, message)` builds the 413's JSON (default: the common
        error body), for an app whose paths answer errors in different shapes."""
        self.app = app
        self.max_bytes = max_bytes
        self.error_body = error_body

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await self._refuse(scope, send)
            return
        seen = 0
        started = False

        async def counting_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise BodyTooLarge(self.max_bytes)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except BodyTooLarge:
            if not started:
                await self._refuse(scope, send)

    async def _refuse(self, scope: Scope, send: Send) -> None:
        message = BodyTooLarge(self.max_bytes).detail
        error = (
            self.error_body(scope["path"], 413, message)
            if self.error_body is not None
            else {"error": {"type": "request_too_large", "message": message}}
        )
        body = json.dumps(error).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})
