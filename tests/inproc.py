"""Our services as apps in the test's own event loop, each served by uvicorn on a free
loopback port (the clients under test speak aiohttp, over a socket): no process of their
own. Each app is built from a settings object (not the environment); uvicorn runs its
lifespan as a server does, and answers 500 for an exception in it. Clients carry the
service token (`hypereyes_harness.procs`)."""

import asyncio
import contextlib
import gc
import socket
from collections.abc import AsyncIterator
from typing import Any

import httpx
import uvicorn

from hypereyes_harness.procs import SERVICE_AUTH
from hypereyes_policy_sim.app import create_app as create_policy_sim
from hypereyes_policy_sim.settings import SimSettings
from hypereyes_search.app import create_app as create_search_adapter
from hypereyes_search.settings import SearchSettings
from tests.waits import eventually


@contextlib.asynccontextmanager
async def serve(app: Any, path: str = "") -> AsyncIterator[httpx.AsyncClient]:
    """An httpx client of `app` (base URL: where it listens, then `path`), started and,
    on exit, shut down."""
    listening = socket.socket()
    listening.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    serving = asyncio.create_task(server.serve(sockets=[listening]))

    async def started() -> bool:
        if serving.done():
            serving.result()  # it failed to start: say why
        return server.started

    try:
        await eventually(started, timeout_s=30, what="the in-process server to start")
        port = listening.getsockname()[1]
        base_url = f"http://127.0.0.1:{port}{path}"
        async with httpx.AsyncClient(base_url=base_url, headers=SERVICE_AUTH) as http:
            yield http
    finally:
        server.should_exit = True
        await serving
        listening.close()


@contextlib.asynccontextmanager
async def search_adapter(settings: SearchSettings) -> AsyncIterator[httpx.AsyncClient]:
    """The search adapter; it opens `settings.REDIS_URL` in its lifespan."""
    try:
        async with serve(create_search_adapter(settings)) as http:
            yield http
    finally:
        # Its start-up freezes every live object out of GC scans: right for a service,
        # a leak in a test session that starts one per test.
        gc.unfreeze()


def policy_sim(settings: SimSettings) -> contextlib.AbstractAsyncContextManager[httpx.AsyncClient]:
    """policy-sim; the client's base URL is the OpenAI API's (`…/v1`), as POLICY_URL is."""
    return serve(create_policy_sim(settings), "/v1")
