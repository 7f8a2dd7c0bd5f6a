"""An ASGI middleware that refuses request bodies over a size limit with a 413, and JSON
bodies whose shape would take long to parse.

Parsing JSON and validating it into models takes time per value, not per byte: a 17 MB
body of 540,000 small objects held an event loop for 23 s, while 20 MB of one base64
image parses in 30 ms. So a JSON body's objects and arrays (`{`, `[`) and its separators
(`,`) are counted as its chunks arrive, and a body over either bound is refused before
anything parses it. The counts include braces and commas inside strings: the bounds are
set far above what any question's text can hold.
"""

import json
from collections.abc import Callable
from dataclasses import dataclass

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send


class BodyTooLarge(HTTPException):
    """An HTTPException, so that frameworks reading the body pass it through as a 413."""

    def __init__(self, max_bytes: int) -> None:
        super().__init__(413, f"the request body is over the limit of {max_bytes:,} bytes")


@dataclass(frozen=True)
class JsonShape:
    """Bounds on a JSON body's values, counted before it is parsed."""

    max_containers: int
    """Objects and arrays."""
    max_separators: int
    """Commas: array items and object members beyond each container's first."""

    def over(self, containers: int, separators: int) -> "ShapeTooLarge | None":
        if containers > self.max_containers:
            return ShapeTooLarge("objects and arrays", self.max_containers)
        if separators > self.max_separators:
            return ShapeTooLarge("values", self.max_separators)
        return None


class ShapeTooLarge(HTTPException):
    def __init__(self, what: str, limit: int) -> None:
        super().__init__(
            413,
            f"the JSON body has more than {limit:,} {what}: send fewer messages, input "
            "items or content parts (or start a new conversation)",
        )


class BodySizeLimit:
    """Checks `Content-Length` up front and counts streamed (chunked) bodies as they arrive,
    so an oversized body is refused before it is buffered whole; with `json_shape`, a JSON
    body's objects, arrays and commas too."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        max_bytes: int,
        json_shape: JsonShape | None = None,
        error_body: Callable[[str, int, str], dict[str, object]] | None = None,
    ) -> None:
        """`error_body(path, status, message)` builds the 413's JSON (default: the common
        error body), for an app whose paths answer errors in different shapes."""
        self.app = app
        self.max_bytes = max_bytes
        self.json_shape = json_shape
        self.error_body = error_body

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        declared = headers.get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await self._refuse(scope, send, BodyTooLarge(self.max_bytes))
            return
        shape = self.json_shape if _is_json(headers.get(b"content-type", b"")) else None
        seen = containers = separators = 0
        started = False

        async def counting_receive() -> Message:
            nonlocal seen, containers, separators
            message = await receive()
            if message["type"] != "http.request":
                return message
            chunk: bytes = message.get("body", b"")
            seen += len(chunk)
            if seen > self.max_bytes:
                raise BodyTooLarge(self.max_bytes)
            if shape is None:
                return message
            containers += chunk.count(b"{") + chunk.count(b"[")
            separators += chunk.count(b",")
            over = shape.over(containers, separators)
            if over is None:
                return message
            # Read to its end (within the size limit), unparsed: the client then gets its
            # 413 on a connection that was read whole, not a reset in mid-upload.
            while message.get("more_body", False):
                message = await receive()
                seen += len(message.get("body", b""))
                if message["type"] != "http.request" or seen > self.max_bytes:
                    raise over
            raise over

        async def tracking_send(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except (BodyTooLarge, ShapeTooLarge) as exc:
            if not started:
                await self._refuse(scope, send, exc)

    async def _refuse(self, scope: Scope, send: Send, refusal: HTTPException) -> None:
        message = refusal.detail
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


def _is_json(content_type: bytes) -> bool:
    """A JSON body, or one read as JSON for want of a type (the OpenAI routes do so)."""
    kind = content_type.split(b";", 1)[0].strip().lower()
    return kind in (b"", b"application/json") or kind.endswith(b"+json")
