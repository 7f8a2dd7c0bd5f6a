"""The gateway's HTTP app, assembled: its parts, middleware, error handlers and routers
(`/v1/ask`, `/v1/runs/…`, the OpenAI-compatible API, health, metrics, the run viewer)."""

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI

from hypereyes import docs, health
from hypereyes.body_limit import BodySizeLimit, JsonShape
from hypereyes.health import NotReady
from hypereyes.redis_client import create_redis
from hypereyes.telemetry import mount_metrics
from hypereyes_gateway import __version__, errors, openapi
from hypereyes_gateway.auth import KeyRing
from hypereyes_gateway.deps import Parts, parts_of
from hypereyes_gateway.fetch import ImageFetcher
from hypereyes_gateway.gateway import Gateway
from hypereyes_gateway.inputs import Inputs
from hypereyes_gateway.openai.chat import router as openai
from hypereyes_gateway.openai.responses import router as responses_router
from hypereyes_gateway.request_metrics import RequestMetrics
from hypereyes_gateway.routes import ask, recordings, runs, viewer
from hypereyes_gateway.settings import GatewaySettings
from hypereyes_orchestrator.client import OrchestratorClient
from hypereyes_search.recordings import Recordings

log = logging.getLogger("hypereyes_gateway")


def _parts(settings: GatewaySettings) -> Parts:
    keys = KeyRing.load(settings.HYPEREYES_API_KEYS, settings.HYPEREYES_API_KEYS_FILE)
    redis = create_redis(settings, name="hypereyes-gateway")
    fetcher = ImageFetcher(
        max_bytes=settings.GATEWAY_MAX_IMAGE_BYTES,
        timeout_s=settings.GATEWAY_FETCH_TIMEOUT_S,
        max_redirects=settings.GATEWAY_FETCH_MAX_REDIRECTS,
        allow=settings.allowlist(),
    )
    runs = OrchestratorClient(redis, ttl_s=settings.ORCH_RUN_TTL_S)
    gateway = Gateway(settings, redis, runs, Inputs(settings, fetcher))
    return Parts(settings, redis, keys, fetcher, gateway, runs, Recordings(redis))


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    built = parts_of(app)
    log.info("gateway %s: model=%s", __version__, built.settings.GATEWAY_MODEL)
    yield
    await built.runs.aclose()
    await built.fetcher.aclose()
    await built.redis.aclose()


def create_app(settings: GatewaySettings) -> FastAPI:
    app = FastAPI(
        title="HyperEyes gateway",
        version=__version__,
        summary="Ask questions about images: a parallel multimodal search agent, served.",
        lifespan=lifespan,
        # No redirect from a trailing slash: FastAPI's would name the request's Host.
        redirect_slashes=False,
        # Served by `docs.install`, from the service itself rather than a CDN.
        docs_url=None,
        redoc_url=None,
    )
    app.state.parts = _parts(settings)
    app.add_middleware(RequestMetrics)
    app.add_middleware(
        BodySizeLimit,
        max_bytes=settings.GATEWAY_MAX_BODY_BYTES,
        json_shape=JsonShape(settings.GATEWAY_MAX_JSON_OBJECTS, settings.GATEWAY_MAX_JSON_VALUES),
        error_body=errors.body_for,
    )
    errors.install(app)
    openapi.install(app)
    mount_metrics(app)
    for module in (ask, runs, recordings, openai, responses_router, viewer):
        app.include_router(module.router)
    health.install(app, _Probes(app.state.parts.runs))
    docs.install(app)
    return app


@dataclass(frozen=True)
class _Probes:
    """Ready: Redis answers and an orchestrator worker is alive (else every ask is a 503)."""

    runs: OrchestratorClient

    def health(self) -> dict[str, Any]:
        return {}

    async def ready(self) -> dict[str, Any]:
        workers = await health.redis_answers(self.runs.workers())
        if not workers:
            raise NotReady("no orchestrator worker is alive")
        return {"workers": len(workers)}
