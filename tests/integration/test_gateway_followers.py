"""Many clients waiting at once on one gateway process: sync asks, SSE streams and chat
streams of runs that take seconds (policy-sim at 0.5 s a turn). Every run completes, every
streaming client gets every event exactly once and in order, nothing answers 5xx, and the
gateway follows them all over a few Redis connections (`CLIENT LIST`), not one each."""

import asyncio
import json
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import redis

from tests.stack import Stack, stack

CLIENTS = 240  # a third each: sync, SSE, chat stream
GATEWAY_CONNECTIONS = 16
"""The bound the design promises for one gateway process, whatever its followers."""


@pytest.fixture(scope="module")
def hx() -> Iterator[Stack]:
    with stack(
        sim_env={"SIM_TTFT_MS": "500"},
        worker_env={"ORCH_CONCURRENCY": "512"},
        GATEWAY_MAX_CONCURRENT_RUNS=1000,
        GATEWAY_RATE_LIMIT_RPM=100_000,
        GATEWAY_MAX_BACKLOG=1000,
    ) as running:
        yield running


def gateway_connections(url: str) -> int:
    client = redis.Redis.from_url(url)
    try:
        listed: list[dict[str, Any]] = client.client_list()
        return sum(c.get("name") == "hypereyes-gateway" for c in listed)
    finally:
        client.close()


async def sync_ask(http: httpx.AsyncClient, n: int) -> None:
    answer = await http.post("/v1/ask", json={"question": f"What is Hubble? ({n})"})
    assert answer.status_code == 200 and answer.json()["status"] == "completed", answer.text


async def sse_ask(http: httpx.AsyncClient, n: int) -> None:
    body = {"question": f"What is Hubble? ({n})", "options": {"stream": True}}
    ids, kinds = [], []
    async with http.stream("POST", "/v1/ask", json=body) as stream:
        assert stream.status_code == 200
        async for line in stream.aiter_lines():
            if line.startswith("id: "):
                ids.append(line.removeprefix("id: "))
            elif line.startswith("event: "):
                kinds.append(line.removeprefix("event: "))
    assert kinds[0] == "run.started" and kinds[-1] == "run.finished", kinds
    assert kinds.count("run.finished") == 1 and "stream.error" not in kinds
    assert len(set(ids)) == len(ids) == len(kinds)  # each event once
    assert ids == sorted(ids, key=lambda i: tuple(map(int, i.split("-"))))  # in order


async def chat_stream(http: httpx.AsyncClient, n: int) -> None:
    body = {
        "model": "hypereyes",
        "stream": True,
        "messages": [{"role": "user", "content": f"What is Hubble? ({n})"}],
    }
    chunks = []
    async with http.stream("POST", "/v1/chat/completions", json=body) as stream:
        assert stream.status_code == 200
        async for line in stream.aiter_lines():
            if line.startswith("data: ") and line != "data: [DONE]":
                chunks.append(json.loads(line.removeprefix("data: ")))
    assert "error" not in chunks[-1], chunks[-1]
    assert chunks[-1]["choices"][0]["finish_reason"] == "stop"


async def test_hundreds_of_waiting_clients_share_a_few_redis_connections(hx: Stack) -> None:
    limits = httpx.Limits(max_connections=CLIENTS + 10)
    async with httpx.AsyncClient(
        base_url=hx.gateway, headers=hx.headers(), timeout=120, limits=limits
    ) as http:
        kinds = (sync_ask, sse_ask, chat_stream)
        clients = [asyncio.create_task(kinds[n % 3](http, n)) for n in range(CLIENTS)]
        most = 0
        while not all(c.done() for c in clients):  # sampled while they wait
            most = max(most, gateway_connections(hx.redis_url))
            await asyncio.wait(clients, timeout=0.2)
        await asyncio.gather(*clients)  # each asserts its own answer
    assert 0 < most <= GATEWAY_CONNECTIONS, most
