"""The worker process: the durable run loop, with `/healthz`, `/readyz` and `/metrics`."""

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.responses import JSONResponse
from redis.exceptions import RedisError

from hypereyes.errors import error_response, install_error_handlers
from hypereyes.redis_client import create_redis
from hypereyes.telemetry import mount_metrics
from hypereyes_orchestrator import __version__
from hypereyes_orchestrator.engine import Engine
from hypereyes_orchestrator.policy import PolicyClient
from hypereyes_orchestrator.settings import OrchestratorSettings
from hypereyes_orchestrator.worker import Worker
from hypereyes_search.client import SearchClient

log = logging.getLogger("hypereyes_orchestrator")


def create_app(settings: OrchestratorSettings) -> FastAPI:
    redis = create_redis(settings, name="hypereyes-orchestrator")
    policy = PolicyClient(settings)
    search = SearchClient(settings.SEARCH_URL, token=settings.service_token)
    worker = Worker(settings, redis, Engine(policy, search))

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        log.info(
            "orchestrator worker %s (%s): concurrency=%d policy=%s search=%s",
            worker.name,
            __version__,
            settings.ORCH_CONCURRENCY,
            settings.POLICY_URL,
            settings.SEARCH_URL,
        )
        serving = asyncio.create_task(worker.serve())
        yield
        await worker.stop()
        serving.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await serving
        await policy.aclose()
        await search.aclose()
        await redis.aclose()

    app = FastAPI(
        title="HyperEyes orchestrator worker",
        version=__version__,
        summary="Runs HyperEyes runs from the hx:{runs} stream; submit them with "
        "hypereyes_orchestrator.client.",
        lifespan=lifespan,
        # No redirect from a trailing slash: FastAPI's would name the request's Host.
        redirect_slashes=False,
    )
    install_error_handlers(app)
    mount_metrics(app)

    @app.get("/healthz")
    async def healthz() -> dict[str, str | int]:
        return {"status": "ok", "worker": worker.name, "active_runs": worker.active}

    @app.get("/readyz")
    async def readyz() -> JSONResponse:
        try:
            await redis.ping()
        except RedisError as exc:
            return error_response(503, f"Redis is unreachable ({type(exc).__name__})")
        if not worker.ready():
            return error_response(503, "the worker has not renewed its runs lately")
        return JSONResponse({"status": "ready", "worker": worker.name})

    return app
