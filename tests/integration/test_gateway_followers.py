"""Hundreds (and, in the slow tier, a thousand) clients waiting at once on one gateway
process: sync asks, SSE streams and chat streams of runs that take seconds (policy-sim,
one long turn a run), arriving so that the first answer comes after the last client asked. Every run
completes, every streaming client gets every event exactly once and in order, nothing
answers 5xx, and the gateway follows them all over a few Redis connections (`CLIENT
LIST`), not one each."""

import asyncio
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis

from hypereyes_harness.stack import Stack, stack

GATEWAY_CONNECTIONS = 16
"""The bound the design promises for one gateway process, whatever its followers."""
ANSWER = "<reason>Known.</reason><answer>A space telescope.</answer>"


@dataclass(frozen=True)
class Crowd:
    clients: int
    """A third each: sync asks, SSE streams, chat streams."""
    arrivals_s: float
    """They arrive evenly over this long."""
    turn_ms: int
    """Longer than the arrivals: the first answer comes after the last client asked."""


CROWDS = [
    pytest.param(Crowd(clients=240, arrivals_s=2, turn_ms=8000), id="240"),
    # The slow tier (make test-slow): on a 2-core machine that also runs the worker and
    # this test's clients, 1,000 arrivals over 20 s; a worker calls the policy 256 at once
    # (POLICY_MAX_CONNECTIONS), so 1,000 runs of a 30-s turn take about two minutes.
    pytest.param(
        Crowd(clients=1000, arrivals_s=20, turn_ms=30_000),
        id="1000",
        marks=[pytest.mark.slow, pytest.mark.timeout(400)],
    ),
]


def question(n: int) -> str:
    return f"What is Hubble? ({n})"


@pytest.fixture(params=CROWDS)
def crowd(request: pytest.FixtureRequest) -> Crowd:
    crowd: Crowd = request.param
    return crowd


@pytest.fixture
def hx(crowd: Crowd, tmp_path: Path) -> Iterator[Stack]:
    # Each run one turn that answers: what this measures is the gateway's waiting clients,
    # not the worker's CPU per tool round.
    script = tmp_path / "script.jsonl"
    lines = ({"question": question(n), "turns": [ANSWER]} for n in range(crowd.clients))
    script.write_text("".join(json.dumps(line) + "\n" for line in lines))
    sim = {"SIM_POLICY": "script", "SIM_SCRIPT": str(script), "SIM_TTFT_MS": str(crowd.turn_ms)}
    with stack(
        sim_env=sim,
        worker_env={"ORCH_CONCURRENCY": "1024"},
        GATEWAY_MAX_CONCURRENT_RUNS=crowd.clients,
        GATEWAY_RATE_LIMIT_RPM=100_000,
        GATEWAY_MAX_BACKLOG=crowd.clients,
        # Two cores run the thousand clients' commands, the worker and this test's own
        # clients: once in a while a command waits for one of the 16 connections past the
        # 5-s default, a 503 by design (the overload path: test_overload.py). The bound
        # under test here is the number of connections, not that wait.
        REDIS_POOL_TIMEOUT_S=30,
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
    answer = await http.post("/v1/ask", json={"question": question(n)})
    assert answer.status_code == 200 and answer.json()["status"] == "completed", answer.text


async def sse_ask(http: httpx.AsyncClient, n: int) -> None:
    body = {"question": question(n), "options": {"stream": True}}
    ids, kinds = [], []
    async with http.stream("POST", "/v1/ask", json=body) as stream:
        assert stream.status_code == 200, (stream.status_code, await stream.aread())
        async for line in stream.aiter_lines():
            if line.startswith("id: "):
                ids.append(line.removeprefix("id: "))
            elif line.startswith("event: "):
                kinds.append(line.removeprefix("event: "))
    assert kinds[:2] == ["run.queued", "run.started"] and kinds[-1] == "run.finished", kinds
    assert kinds.count("run.finished") == 1 and "stream.error" not in kinds
    assert len(set(ids)) == len(ids) == len(kinds) - 1  # each event once (run.queued: no id)
    assert ids == sorted(ids, key=lambda i: tuple(map(int, i.split("-"))))  # in order


async def chat_stream(http: httpx.AsyncClient, n: int) -> None:
    body = {
        "model": "hypereyes",
        "stream": True,
        "messages": [{"role": "user", "content": question(n)}],
    }
    chunks = []
    async with http.stream("POST", "/v1/chat/completions", json=body) as stream:
        assert stream.status_code == 200, (stream.status_code, await stream.aread())
        async for line in stream.aiter_lines():
            if line.startswith("data: ") and line != "data: [DONE]":
                chunks.append(json.loads(line.removeprefix("data: ")))
    assert "error" not in chunks[-1], chunks[-1]
    assert chunks[-1]["choices"][0]["finish_reason"] == "stop"


async def test_waiting_clients_share_a_few_redis_connections(hx: Stack, crowd: Crowd) -> None:
    limits = httpx.Limits(max_connections=crowd.clients + 10)
    async with httpx.AsyncClient(
        base_url=hx.gateway, headers=hx.headers(), timeout=300, limits=limits
    ) as http:
        kinds = (sync_ask, sse_ask, chat_stream)
        answered: list[float] = []

        async def client(n: int) -> None:
            await kinds[n % 3](http, n)  # each asserts its own answer
            answered.append(time.monotonic())

        clients = []
        for n in range(crowd.clients):
            clients.append(asyncio.create_task(client(n)))
            await asyncio.sleep(crowd.arrivals_s / crowd.clients)
        last_asked = time.monotonic()
        most = 0
        while not all(c.done() for c in clients):  # sampled while they wait
            most = max(most, gateway_connections(hx.redis_url))
            await asyncio.wait(clients, timeout=0.2)
        await asyncio.gather(*clients)
    assert min(answered) > last_asked  # all of them were waiting at once
    assert 0 < most <= GATEWAY_CONNECTIONS, most
