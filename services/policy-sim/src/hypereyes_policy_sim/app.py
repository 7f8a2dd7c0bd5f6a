"""The simulator's HTTP app: vLLM's OpenAI-compatible endpoints, health and metrics."""

import logging
import time
from typing import Any

from fastapi import APIRouter, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response, StreamingResponse

from hypereyes import docs, health
from hypereyes.errors import describe_location
from hypereyes.openai_chat import ModelCard, ModelList, VLLMChatRequest
from hypereyes.service_token import ServiceAuth, ServiceTokenMissing
from hypereyes.telemetry import mount_metrics
from hypereyes_policy_sim import __version__
from hypereyes_policy_sim.api import ErrorResponse, Faults
from hypereyes_policy_sim.settings import SimSettings
from hypereyes_policy_sim.simulator import SimError, Simulator

log = logging.getLogger("hypereyes_policy_sim")


def _error(status: int, message: str, type: str = "BadRequestError") -> JSONResponse:
    return JSONResponse(ErrorResponse.of(status, message, type), status)


def create_app(settings: SimSettings) -> FastAPI:
    """Raises ServiceTokenMissing without a service token: like vLLM's `--api-key`, every
    route but health and metrics needs it."""
    if settings.HYPEREYES_SERVICE_TOKEN is None:
        raise ServiceTokenMissing("policy simulator")
    app = FastAPI(
        title="HyperEyes policy simulator",
        version=__version__,
        summary="vLLM's OpenAI API answered by a scripted or heuristic policy: not a model.",
        # No redirect from a trailing slash: FastAPI's would name the request's Host.
        redirect_slashes=False,
        # Served by `docs.install`, from the service itself rather than a CDN.
        docs_url=None,
        redoc_url=None,
    )
    app.state.simulator, app.state.settings = Simulator(settings), settings
    tokens = settings.HYPEREYES_SERVICE_TOKEN.get_secret_value()
    app.add_middleware(ServiceAuth, tokens=tokens, service="policy simulator")
    mount_metrics(app)
    app.exception_handler(RequestValidationError)(_invalid)
    app.exception_handler(Exception)(_unexpected)
    health.install(app, _Probes())
    docs.install(app)
    app.include_router(router)
    if settings.SIM_CONTROL:
        app.include_router(control)
    return app


class _Probes:
    """Up is ready: it holds no state another service could lack."""

    def health(self) -> dict[str, Any]:
        return {}

    async def ready(self) -> dict[str, Any]:
        return {}


async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
    first = exc.errors()[0]
    return _error(400, f"{describe_location(first.get('loc', ()))}: {first.get('msg')}")


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    log.error("unhandled error on %s", request.url.path, exc_info=exc)
    return _error(500, "internal error in the simulator; see its log", "InternalServerError")


def _simulator(request: Request) -> Simulator:
    simulator: Simulator = request.app.state.simulator
    return simulator


router = APIRouter()
control = APIRouter(prefix="/_control")
"""Fault control for the reliability campaign, served with SIM_CONTROL only."""


@control.get("/faults")
async def faults(request: Request) -> Faults:
    return _simulator(request).faults


@control.put("/faults")
async def set_faults(request: Request, faults: Faults) -> Faults:
    """Fault bursts: the campaign raises the rates for a while, then lowers them."""
    _simulator(request).faults = faults
    return faults


@router.get("/v1/models")
async def models(request: Request) -> ModelList:
    simulator = _simulator(request)
    card = ModelCard(
        id=simulator.model,
        created=int(time.time()),
        owned_by="hypereyes-policy-sim",
        max_model_len=request.app.state.settings.SIM_MAX_MODEL_LEN,
    )
    return ModelList(data=[card])


@router.post("/v1/chat/completions", response_model=None)
async def chat(request: Request, body: VLLMChatRequest) -> Response:
    simulator = _simulator(request)
    try:
        plan = await simulator.plan(body)
    except SimError as exc:
        return _error(exc.status, exc.message, exc.type)
    if body.stream:
        include_usage = bool(body.stream_options and body.stream_options.include_usage)
        events = simulator.stream(plan, include_usage=include_usage)
        return StreamingResponse(events, media_type="text/event-stream")
    completion = await simulator.complete(plan)
    return Response(completion.model_dump_json(exclude_none=True), media_type="application/json")
