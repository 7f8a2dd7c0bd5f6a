"""In-process services and the engine factory, for integration tests.

The search adapter and policy-sim run as ASGI apps in the test's event loop
(`tests.inproc`); the adapter talks to the session's real Redis. The process-level
equivalents (`adapter`, `heuristic_sim`, `start_adapter`) are in `tests/conftest.py`.
`runs` is the orchestrator's client over the Redis of the module's stack (its `hx`)."""

import contextlib
import itertools
import json
from collections.abc import AsyncIterator, Awaitable
from pathlib import Path
from typing import Any, Protocol

import httpx
import pytest
import redis
from redis.asyncio import Redis

from hypereyes_harness.stack import Stack
from hypereyes_orchestrator.client import OrchestratorClient
from hypereyes_orchestrator.engine import Engine
from hypereyes_orchestrator.policy import PolicyClient
from hypereyes_orchestrator.settings import OrchestratorSettings
from hypereyes_policy_sim.settings import SimSettings
from hypereyes_search.client import SearchClient
from hypereyes_search.settings import SearchSettings
from tests import inproc


@pytest.fixture
async def runs(hx: Stack) -> AsyncIterator[OrchestratorClient]:
    """The runs of the module's stack, read as the gateway reads them."""
    client = Redis.from_url(hx.redis_url)
    yield OrchestratorClient(client)
    await client.aclose()


@pytest.fixture
async def adapter_app(redis_sync: redis.Redis, redis_url: str) -> AsyncIterator[httpx.AsyncClient]:
    """The search adapter on the demo corpus, in-process, on the session's Redis (emptied
    for this test): a client of its API."""
    async with inproc.search_adapter(SearchSettings(REDIS_URL=redis_url)) as http:
        yield http


class SimFactory(Protocol):
    def __call__(
        self, turns: list[str] | None = None, question: str = "Q?", **settings: Any
    ) -> Awaitable[httpx.AsyncClient]: ...


@pytest.fixture
async def sim_app(tmp_path: Path) -> AsyncIterator[SimFactory]:
    """Start policy-sims in-process, all shut down after the test. `await sim_app()` is
    the heuristic policy; `await sim_app(turns, question)` replays `turns` when asked
    `question` (SIM_POLICY=script); other keyword arguments are SimSettings (latency,
    fault injection). Each returns a client of its OpenAI API (base URL `…/v1`)."""
    scripts = itertools.count()
    async with contextlib.AsyncExitStack() as started:

        async def start(
            turns: list[str] | None = None, question: str = "Q?", **settings: Any
        ) -> httpx.AsyncClient:
            if turns is not None:
                script = tmp_path / f"script-{next(scripts)}.jsonl"
                script.write_text(json.dumps({"question": question, "turns": turns}) + "\n")
                settings = {"SIM_POLICY": "script", "SIM_SCRIPT": script, **settings}
            sim = inproc.policy_sim(SimSettings(**settings))
            return await started.enter_async_context(sim)

        yield start


class EngineFactory(Protocol):
    def __call__(
        self,
        policy: str | httpx.AsyncClient,
        search: str | httpx.AsyncClient | None = None,
        *,
        retry_s: float = 0,
        media_by_uuid: bool = True,
    ) -> Engine: ...


@pytest.fixture
async def engine_for(adapter_app: httpx.AsyncClient) -> AsyncIterator[EngineFactory]:
    """Engines (`engine_for(policy, search)`): each service is a URL (a process, a closed
    port) or a client of an in-process app (`sim_app`, `adapter_app`, the default search),
    whose base URL the engine's own clients use."""
    opened: list[PolicyClient | SearchClient] = []

    def make(
        policy: str | httpx.AsyncClient,
        search: str | httpx.AsyncClient | None = None,
        *,
        retry_s: float = 0,
        media_by_uuid: bool = True,
    ) -> Engine:
        policy_url = policy if isinstance(policy, str) else str(policy.base_url)
        settings = OrchestratorSettings(
            POLICY_URL=policy_url,
            POLICY_RETRY_S=retry_s,
            POLICY_BACKOFF_S=0.01,
            POLICY_MEDIA_BY_UUID=media_by_uuid,
        )
        search = adapter_app if search is None else search
        policy_client = PolicyClient(settings)
        search_client = SearchClient(search if isinstance(search, str) else str(search.base_url))
        opened.extend((policy_client, search_client))
        return Engine(policy_client, search_client)

    yield make
    for client in opened:
        await client.aclose()
