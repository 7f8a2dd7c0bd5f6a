"""The gateway's HTTP app: `/v1/ask`, `/v1/runs/…`, the OpenAI-compatible API, health."""

import asyncio
import json
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Header, Query, Request
from fastapi.responses import JSONResponse, Response
from fastapi.sse import EventSourceResponse
from pydantic import ValidationError
from redis.asyncio import Redis
from redis.exceptions import RedisError
from starlette.datastructures import UploadFile
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from hypereyes.body_limit import BodySizeLimit
from hypereyes.errors import ErrorResponse, describe_location, error_response
from hypereyes.redis_client import create_redis
from hypereyes.telemetry import mount_metrics
from hypereyes_gateway import __version__, chat, errors, metrics, sse
from hypereyes_gateway.api import AskRequest, AskResponse
from hypereyes_gateway.auth import KeyRing
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.fetch import ImageFetcher
from hypereyes_gateway.gateway import Ask, Gateway, ImageSource
from hypereyes_gateway.inputs import Inputs
from hypereyes_gateway.settings import GatewaySettings
from hypereyes_orchestrator.api import RunOptions
from hypereyes_orchestrator.client import OrchestratorClient

log = logging.getLogger("hypereyes_gateway")
EVENT_ID = r"^\d{1,20}(-\d{1,20})?$"
ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse} for code in (401, 404, 410, 413, 415, 422, 429, 503)
}
STREAM: dict[int | str, dict[str, Any]] = {
    200: {"description": "Server-Sent Events", "content": {"text/event-stream": {}}}
}
_ASK_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/AskRequest"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["question"],
                    "properties": {
                        "question": {"type": "string"},
                        "image": {"type": "array", "items": {"type": "string", "format": "binary"}},
                        "session_id": {"type": "string"},
                        "options": {"type": "string", "description": "AskOptions as JSON"},
                    },
                }
            },
        },
    }
}


@dataclass
class _State:
    redis: Redis
    keys: KeyRing
    fetcher: ImageFetcher
    gateway: Gateway
    runs: OrchestratorClient


def _build(settings: GatewaySettings) -> _State:
    keys = KeyRing.load(settings.HYPEREYES_API_KEYS, settings.HYPEREYES_API_KEYS_FILE)
    redis = create_redis(settings)
    fetcher = ImageFetcher(
        max_bytes=settings.GATEWAY_MAX_IMAGE_BYTES,
        timeout_s=settings.GATEWAY_FETCH_TIMEOUT_S,
        max_redirects=settings.GATEWAY_FETCH_MAX_REDIRECTS,
        allow=settings.allowlist(),
    )
    runs = OrchestratorClient(redis, ttl_s=settings.ORCH_RUN_TTL_S)
    gateway = Gateway(settings, redis, runs, Inputs(settings, fetcher))
    return _State(redis, keys, fetcher, gateway, runs)


def create_app(settings: GatewaySettings) -> FastAPI:
    state = _build(settings)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        log.info("gateway %s: model=%s", __version__, settings.GATEWAY_MODEL)
        yield
        await state.fetcher.aclose()
        await state.redis.aclose()

    app = FastAPI(
        title="HyperEyes gateway",
        version=__version__,
        summary="Ask questions about images: a parallel multimodal search agent, served.",
        lifespan=lifespan,
    )
    app.add_middleware(_RequestMetrics)
    app.add_middleware(
        BodySizeLimit, max_bytes=settings.GATEWAY_MAX_BODY_BYTES, error_body=errors.body_for
    )
    errors.install(app)
    mount_metrics(app)

    def key(authorization: Annotated[str | None, Header()] = None) -> str:
        key_id = state.keys.identify(authorization)
        if key_id is None:
            raise ApiError(
                401,
                "a valid API key is required: send `Authorization: Bearer <key>`",
                headers={"WWW-Authenticate": "Bearer"},
                reason="auth",
            )
        return key_id

    Key = Annotated[str, Depends(key)]

    @app.post("/v1/ask", response_model=AskResponse, responses=ERRORS, openapi_extra=_ASK_BODY)
    async def ask(request: Request, key_id: Key) -> Response:
        """Ask a question about images; the answer, or (`options.stream` or `Accept:
        text/event-stream`) the run's events as Server-Sent Events."""
        body, uploads = await _ask_body(request)
        run_id = await state.gateway.submit(
            key_id,
            Ask(
                question=body.question,
                images=[*body.images, *uploads],
                options=_run_options(body.options.model_dump()),
                session_id=body.session_id,
            ),
        )
        trajectory = body.options.include_trajectory
        headers = {"Location": f"/v1/runs/{run_id}", "X-Run-Id": run_id}
        if body.options.stream or "text/event-stream" in request.headers.get("accept", ""):
            return EventSourceResponse(
                _stream(state, key_id, run_id, "0-0", trajectory, release=True), headers=headers
            )
        info = await _wait(state, key_id, run_id, body.options.timeout_s)
        return _json(AskResponse.of(info, trajectory=trajectory), headers)

    @app.get("/v1/runs/{run_id}", response_model=AskResponse, responses=ERRORS)
    async def run(key_id: Key, run_id: str, trajectory: bool = False) -> Response:
        """A run's state: queued, running, or finished with its answer."""
        info = await state.gateway.info(key_id, run_id)
        return _json(AskResponse.of(info, trajectory=trajectory))

    @app.get("/v1/runs/{run_id}/events", responses={**ERRORS, **STREAM})
    async def events(
        key_id: Key,
        run_id: str,
        last_event_id: Annotated[str | None, Header(pattern=EVENT_ID)] = None,
        after: Annotated[str | None, Query(pattern=EVENT_ID)] = None,
    ) -> Response:
        """The run's events as Server-Sent Events, from the start or after `Last-Event-ID`
        (or `?after=`), until `run.finished`."""
        await state.gateway.info(key_id, run_id)
        start = last_event_id or after or "0-0"
        return EventSourceResponse(_stream(state, key_id, run_id, start, False, release=False))

    @app.post("/v1/runs/{run_id}/cancel", response_model=AskResponse, responses=ERRORS)
    async def cancel(key_id: Key, run_id: str) -> Response:
        """Cancel a run: a queued one ends now, a running one within about a second."""
        return _json(AskResponse.of(await state.gateway.cancel(key_id, run_id)))

    chat.install(app, state.gateway, settings, Key)

    @app.get("/healthz")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz")
    async def readyz() -> JSONResponse:
        try:
            workers = await state.runs.workers()
        except RedisError as exc:
            return error_response(503, f"Redis is unreachable ({type(exc).__name__})")
        if not workers:
            return error_response(503, "no orchestrator worker is alive")
        return JSONResponse({"status": "ready", "workers": len(workers)})

    return app


def _run_options(options: dict[str, Any]) -> RunOptions:
    keep = {"max_turns", "max_tool_calls", "temperature", "timeout_s"}
    return RunOptions(**{k: v for k, v in options.items() if k in keep})


async def _ask_body(request: Request) -> tuple[AskRequest, list[ImageSource]]:
    content_type = request.headers.get("content-type", "")
    if content_type.startswith("multipart/form-data"):
        return await _multipart(request)
    if not content_type.startswith("application/json"):
        raise ApiError(
            415,
            "send JSON (Content-Type: application/json) or a form (multipart/form-data)",
            reason="invalid",
        )
    try:
        return AskRequest.model_validate_json(await request.body()), []
    except ValidationError as exc:
        raise _invalid(exc) from None


FORM_FIELDS = ("question", "session_id", "options")


async def _multipart(request: Request) -> tuple[AskRequest, list[ImageSource]]:
    form = await request.form(max_files=51, max_fields=20)
    try:
        unknown = sorted(set(form.keys()) - {"image", *FORM_FIELDS})
        if unknown:
            raise _form_error(
                f"unknown form part `{unknown[0]}`: images go in `image` parts, the rest in "
                "`question`, `session_id` and `options` (JSON)",
                unknown[0],
            )
        uploads: list[ImageSource] = []
        for n, part in enumerate(form.getlist("image")):
            if not isinstance(part, UploadFile):
                raise _form_error("`image` parts must be files", "image")
            uploads.append((f"image[{n}] ({part.filename or 'unnamed'})", await part.read()))
        fields: dict[str, Any] = {}
        for name in FORM_FIELDS:
            value = form.get(name)
            if isinstance(value, UploadFile):
                raise _form_error(f"`{name}` must be a text field, not a file", name)
            if value is not None:
                fields[name] = value
        if "question" not in fields:
            raise _form_error("the form has no `question` field", "question")
        if "options" in fields:
            fields["options"] = json.loads(fields["options"])
        return AskRequest.model_validate(fields), uploads
    except ValidationError as exc:
        raise _invalid(exc) from None
    except json.JSONDecodeError:
        raise _form_error("`options` is not valid JSON", "options") from None
    finally:
        await form.close()


def _form_error(message: str, param: str) -> ApiError:
    return ApiError(422, message, param=param, reason="invalid")


def _invalid(exc: ValidationError) -> ApiError:
    first = exc.errors()[0]
    if first.get("type") == "json_invalid":
        return ApiError(422, "the body is not valid JSON", reason="invalid")
    param = describe_location(first.get("loc", ()))
    more = f" (and {exc.error_count() - 1} more problems)" if exc.error_count() > 1 else ""
    return ApiError(
        422, f"{param}: {first.get('msg', 'invalid')}{more}", param=param, reason="invalid"
    )


async def _wait(state: _State, key_id: str, run_id: str, timeout_s: float) -> Any:
    # The run has its own deadline; this one also covers its time in the queue.
    try:
        async with asyncio.timeout(timeout_s + 120):
            return await state.gateway.finished(key_id, run_id)
    except TimeoutError:
        raise ApiError(504, f"the run has not finished; follow it at /v1/runs/{run_id}") from None


async def _stream(
    state: _State, key_id: str, run_id: str, after: str, trajectory: bool, *, release: bool
) -> AsyncIterator[bytes]:
    """The run's events as SSE frames; `release`: free the key's run slot at the end (a
    client that leaves early keeps it until the run ends and the next admission sees so)."""
    metrics.STREAMS.inc()
    try:
        async for event in sse.with_keepalive(state.gateway.events(key_id, run_id, after)):
            if isinstance(event, bytes):
                yield event
                continue
            data: Any = event.data
            if event.type == "run.finished":
                if release:
                    await state.gateway.release(key_id, run_id)
                info = await state.gateway.info(key_id, run_id)
                data = AskResponse.of(info, trajectory=trajectory).model_dump(exclude_none=True)
            yield sse.frame(event.type, data, id=event.id)
    finally:
        metrics.STREAMS.dec()


def _json(body: AskResponse, headers: dict[str, str] | None = None) -> Response:
    return Response(
        body.model_dump_json(exclude_none=True), media_type="application/json", headers=headers
    )


class _RequestMetrics:
    """Requests by route template and status, and the time to their first byte."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        began = time.perf_counter()

        async def timed(message: Message) -> None:
            if message["type"] == "http.response.start":
                route = getattr(scope.get("route"), "path", "unmatched")
                metrics.REQUESTS.labels(route, str(message["status"])).inc()
                metrics.DURATION.labels(route).observe(time.perf_counter() - began)
            await send(message)

        await self.app(scope, receive, timed)
