"""Our services as ASGI apps in the test's own event loop, reached over httpx's ASGI
transport: no process and no port. Each app is built from a settings object (not the
environment) and its lifespan runs as a server runs it (`asgi_lifespan`)."""

import contextlib
import gc
from collections.abc import AsyncIterator
from typing import Any

import httpx
from asgi_lifespan import LifespanManager

from hypereyes_policy_sim.app import create_app as create_policy_sim
from hypereyes_policy_sim.settings import SimSettings
from hypereyes_search.app import create_app as create_search_adapter
from hypereyes_search.settings import SearchSettings

POLICY_SIM_URL = "http://policy-sim/v1"
"""The base URL of an in-process policy-sim (a name only: nothing listens there)."""
SEARCH_ADAPTER_URL = "http://search-adapter"


@contextlib.asynccontextmanager
async def serve(app: Any, base_url: str) -> AsyncIterator[httpx.AsyncClient]:
    """An httpx client whose requests go to `app`, started and, on exit, shut down.

    An exception in the app becomes a 500, as a server would answer, rather than being
    raised into the client: the code under test sees what it would see over a socket."""
    async with LifespanManager(app) as manager:
        transport = httpx.ASGITransport(manager.app, raise_app_exceptions=False)
        async with httpx.AsyncClient(transport=transport, base_url=base_url) as http:
            yield http


@contextlib.asynccontextmanager
async def search_adapter(settings: SearchSettings) -> AsyncIterator[httpx.AsyncClient]:
    """The search adapter; it opens `settings.REDIS_URL` in its lifespan."""
    try:
        async with serve(create_search_adapter(settings), SEARCH_ADAPTER_URL) as http:
            yield http
    finally:
        # Its start-up freezes every live object out of GC scans: right for a service,
        # a leak in a test session that starts one per test.
        gc.unfreeze()


def policy_sim(settings: SimSettings) -> contextlib.AbstractAsyncContextManager[httpx.AsyncClient]:
    """policy-sim; the client's base URL is the OpenAI API's (`…/v1`), as POLICY_URL is."""
    return serve(create_policy_sim(settings), POLICY_SIM_URL)
