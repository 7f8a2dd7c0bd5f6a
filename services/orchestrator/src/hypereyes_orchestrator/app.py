"""The worker process: the durable run loop, with `/healthz`, `/readyz` and `/metrics`."""

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI

from hypereyes import docs, health
from hypereyes.errors import install_error_handlers
from hypereyes.health import NotReady
from hypereyes.redis_client import RedisClient, create_redis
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
        # Served by `docs.install`, from the service itself rather than a CDN.
        docs_url=None,
        redoc_url=None,
    )
    install_error_handlers(app)
    mount_metrics(app)
    health.install(app, _Probes(worker, redis))
    docs.install(app)
    return app


@dataclass(frozen=True)
class _Probes:
    worker: Worker
    redis: RedisClient

    def health(self) -> dict[str, Any]:
        return {"worker": self.worker.name, "active_runs": self.worker.active}

    async def ready(self) -> dict[str, Any]:
        await health.redis_answers(self.redis.ping())
        if not self.worker.ready():
            raise NotReady("the worker has not renewed its runs lately")
        return {"worker": self.worker.name}
