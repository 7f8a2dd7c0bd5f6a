"""Errors: one JSON body everywhere, in OpenAI's vocabulary on the OpenAI-compatible paths.

`{"error": {"type", "message", "param", "code"}}`. On `/v1/chat/completions` and
`/v1/models` the `type` and `code` are OpenAI's (`invalid_request_error`,
`invalid_api_key`, …) so the `openai` SDK raises the matching exception; elsewhere they are
the services' common ones (`hypereyes.errors`).
"""

from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from redis.exceptions import OutOfMemoryError, RedisError
from starlette.exceptions import HTTPException

from hypereyes import errors as common
from hypereyes.openai_chat import OpenAIError, OpenAIErrorResponse
from hypereyes_gateway import metrics

OPENAI_PATHS = ("/v1/chat/", "/v1/models", "/v1/responses")
_OPENAI_TYPES = {
    400: ("invalid_request_error", None),
    401: ("invalid_request_error", "invalid_api_key"),
    404: ("invalid_request_error", "not_found"),
    413: ("invalid_request_error", "request_too_large"),
    415: ("invalid_request_error", None),
    422: ("invalid_request_error", None),
    429: ("rate_limit_error", "rate_limit_exceeded"),
    502: ("server_error", None),
    503: ("server_error", "unavailable"),
    504: ("server_error", "timeout"),
}


class ApiError(Exception):
    """A request refused, with what to tell the client; `reason` (bounded) counts it in
    `hypereyes_gateway_rejections_total`."""

    def __init__(
        self,
        status: int,
        message: str,
        *,
        param: str | None = None,
        headers: dict[str, str] | None = None,
        reason: str | None = None,
    ) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.param = param
        self.headers = headers
        self.reason = reason


def respond(request: Request, error: ApiError) -> JSONResponse:
    path = request.url.path
    # OpenAI says 400 for bad input.
    status = 400 if error.status == 422 and path.startswith(OPENAI_PATHS) else error.status
    body = body_for(path, status, error.message, error.param)
    return JSONResponse(body, status, headers=error.headers)


def body_for(path: str, status: int, message: str, param: str | None = None) -> dict[str, object]:
    """The error body for `path`: OpenAI's on its paths, the common one elsewhere."""
    if not path.startswith(OPENAI_PATHS):
        detail = common.ErrorDetail(type=common.error_type(status), message=message, param=param)
        return common.ErrorResponse(error=detail).model_dump(exclude_none=True)
    kind, code = _OPENAI_TYPES.get(status, ("server_error", None))
    error = OpenAIError(message=message, type=kind, param=param, code=code)
    return OpenAIErrorResponse(error=error).model_dump()


def validation_message(errors: Sequence[Any]) -> tuple[str, str | None]:
    """The message and parameter of a request's first problem. A validator that refuses a
    parameter by name (the chat request's unsupported ones) puts it in the error's
    context as `param`, and its message says the rest."""
    first = errors[0]
    param = (first.get("ctx") or {}).get("param")
    if isinstance(param, str):
        return str(first["msg"]), param
    return common.validation_message(errors)


def install(app: FastAPI) -> None:
    common.install_error_handlers(app)

    @app.exception_handler(ApiError)
    async def _api(request: Request, exc: ApiError) -> JSONResponse:
        if exc.reason is not None:
            metrics.REJECTED.labels(exc.reason).inc()
        return respond(request, exc)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        message, param = validation_message(exc.errors())
        metrics.REJECTED.labels("invalid").inc()
        return respond(request, ApiError(422, message, param=param))

    @app.exception_handler(RedisError)
    async def _redis(request: Request, exc: RedisError) -> JSONResponse:
        # The pool momentarily exhausted, or Redis away: a refusal to retry, not a failure.
        if isinstance(exc, OutOfMemoryError):  # maxmemory reached: it never evicts a run
            metrics.REJECTED.labels("store_full").inc()  # alert RedisFull
            message = "the service's store is full; retry later (its operators are alerted)"
            return respond(request, ApiError(503, message, headers={"Retry-After": "30"}))
        metrics.REJECTED.labels("unavailable").inc()
        message = f"the service's store is busy or unreachable ({type(exc).__name__}); retry"
        return respond(request, ApiError(503, message, headers={"Retry-After": "2"}))

    @app.exception_handler(HTTPException)
    async def _http(request: Request, exc: HTTPException) -> JSONResponse:
        headers = dict(exc.headers) if exc.headers else None
        message = str(exc.detail)
        if isinstance(exc.__cause__, RecursionError):  # FastAPI's body parser gave up
            message = "the body is nested too deeply to be read; send flatter JSON"
            metrics.REJECTED.labels("invalid").inc()
        return respond(request, ApiError(exc.status_code, message, headers=headers))
