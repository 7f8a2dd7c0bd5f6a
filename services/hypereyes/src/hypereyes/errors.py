"""The JSON error body every service answers with, and the handlers that produce it.

`{"error": {"type": "...", "message": "...", "param": "..."}}`: a message a person can
act on, never a stack trace.
"""

import logging
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ValidationError
from starlette.exceptions import HTTPException
from starlette.requests import ClientDisconnect

log = logging.getLogger(__name__)

_TYPES = {
    400: "invalid_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "request_too_large",
    415: "unsupported_media_type",
    422: "invalid_request",
    429: "rate_limited",
    503: "unavailable",
}


CLIENT_CLOSED = 499
"""The status a request is answered (and counted) with when its client hung up before its
body was read: nginx's "client closed request". Nobody reads it, and it is no 5xx: a
client leaving is normal, not the service failing."""


class ErrorDetail(BaseModel):
    type: str
    message: str
    param: str | None = None


class ErrorResponse(BaseModel):
    error: ErrorDetail


def error_message(content: bytes) -> str:
    """What an error response says, for a client to show: the body's `error.message`
    (ours, or OpenAI's), else the body's first 200 characters."""
    try:
        return ErrorResponse.model_validate_json(content).error.message
    except ValidationError:
        return content[:200].decode(errors="replace")


def error_type(status: int) -> str:
    return _TYPES.get(status, "error")


def error_response(
    status: int,
    message: str,
    *,
    type: str | None = None,
    param: str | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    detail = ErrorDetail(type=type or error_type(status), message=message, param=param)
    return JSONResponse(
        ErrorResponse(error=detail).model_dump(exclude_none=True), status, headers=headers
    )


def describe_location(loc: Sequence[int | str]) -> str:
    """`("body", "entries", 2, "text")` → `entries[2].text`."""
    out = ""
    previous: int | str | None = None
    for part in loc:
        # A tagged union repeats its tag (our tags are field names): entries[0].text.text.
        # A union names the member it tried (`list[tagged-union[…]]`): not a field.
        skip = part == previous or (part in ("body", "query", "path") and not out)
        skip = skip or (isinstance(part, str) and "[" in part)
        previous = part
        if skip:
            continue
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "body"


def validation_message(errors: Sequence[Any]) -> tuple[str, str | None]:
    first = _closest(errors)
    if first.get("type") == "json_invalid":
        return (
            f"the body is not valid JSON ({first.get('ctx', {}).get('error', 'parse error')})",
            None,
        )
    param = describe_location(first.get("loc", ()))
    if param == "body" and first.get("type") in ("model_attributes_type", "dict_type", "missing"):
        return "the body must be a JSON object (Content-Type: application/json)", None
    more = f" (and {len(errors) - 1} more problems)" if len(errors) > 1 else ""
    return f"{param}: {first.get('msg', 'invalid')}{more}", param


def _closest(errors: Sequence[Any]) -> Any:
    """The first error, unless it is a union member of the wrong type (`content` is not a
    string) and another member got further (`content[0].image_url`): then that one."""
    first = errors[0]
    loc = tuple(first.get("loc", ()))
    if not str(first.get("type", "")).endswith("_type") or not loc:
        return first
    for other in errors[1:]:
        other_loc = tuple(other.get("loc", ()))
        if other_loc[: len(loc) - 1] == loc[:-1] and len(other_loc) > len(loc):
            return other
    return first


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        message, param = validation_message(exc.errors())
        return error_response(422, message, param=param)

    @app.exception_handler(HTTPException)
    async def _http(_: Request, exc: HTTPException) -> JSONResponse:
        headers = dict(exc.headers) if exc.headers else None
        return error_response(exc.status_code, str(exc.detail), headers=headers)

    @app.exception_handler(ClientDisconnect)
    async def _gone(request: Request, _: ClientDisconnect) -> Response:
        # A client that hangs up mid-upload: one line, no traceback. Nothing was done for
        # the request yet (a route reads its body before acting on it).
        log.info(
            "the client hung up before its request's body arrived: %s %s",
            request.method,
            request.url.path,
        )
        return Response(status_code=CLIENT_CLOSED)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
        return error_response(
            500, "internal error; the service's log has the details", type="internal_error"
        )
