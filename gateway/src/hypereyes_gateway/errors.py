"""Errors: one JSON body everywhere, in OpenAI's vocabulary on the OpenAI-compatible paths.

`{"error": {"type", "message", "param", "code"}}`. On `/v1/chat/completions` and
`/v1/models` the `type` and `code` are OpenAI's (`invalid_request_error`,
`invalid_api_key`, …) so the `openai` SDK raises the matching exception; elsewhere they are
the services' common ones (`hypereyes.errors`).
"""

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException

from hypereyes import errors as common
from hypereyes_gateway import metrics

OPENAI_PATHS = ("/v1/chat/", "/v1/models")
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
    if not request.url.path.startswith(OPENAI_PATHS):
        return common.error_response(
            error.status, error.message, param=error.param, headers=error.headers
        )
    status = 400 if error.status == 422 else error.status  # OpenAI says 400 for bad input
    return JSONResponse(
        body_for(request.url.path, status, error.message, error.param),
        status,
        headers=error.headers,
    )


def body_for(path: str, status: int, message: str, param: str | None = None) -> dict[str, object]:
    """The error body for `path`: OpenAI's on its paths, the common one elsewhere."""
    if not path.startswith(OPENAI_PATHS):
        detail = common.ErrorDetail(type=common.error_type(status), message=message, param=param)
        return common.ErrorResponse(error=detail).model_dump(exclude_none=True)
    kind, code = _OPENAI_TYPES.get(status, ("server_error", None))
    return {"error": {"message": message, "type": kind, "param": param, "code": code}}


def install(app: FastAPI) -> None:
    common.install_error_handlers(app)

    @app.exception_handler(ApiError)
    async def _api(request: Request, exc: ApiError) -> JSONResponse:
        if exc.reason is not None:
            metrics.REJECTED.labels(exc.reason).inc()
        return respond(request, exc)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        message, param = common.validation_message(exc.errors())
        status = 400 if request.url.path.startswith(OPENAI_PATHS) else 422
        metrics.REJECTED.labels("invalid").inc()
        return respond(request, ApiError(status, message, param=param))

    @app.exception_handler(HTTPException)
    async def _http(request: Request, exc: HTTPException) -> JSONResponse:
        headers = dict(exc.headers) if exc.headers else None
        return respond(request, ApiError(exc.status_code, str(exc.detail), headers=headers))
