"""Arrivals at several times what the workers can take, on the real stack: one worker of
4 runs at once, policy-sim at 1 s a turn (a run: about 2 s, so about 2 runs a second),
asks arriving at 8 a second. The gateway refuses what it can't serve in time — 429 or 503,
each with `Retry-After` and a message, counted by reason — and never answers 500; every
run it admits completes within its timeout."""

import asyncio
import re
from collections import Counter
from collections.abc import Iterator

import httpx
import pytest

from hypereyes_harness.stack import Stack, stack

ARRIVALS_PER_S = 8
SECONDS = 10
TIMEOUT_S = 60.0
"""Half the asks': the backlog's bound refuses them, not their deadline."""
SHORT_TIMEOUT_S = 3.0
"""The others': once the queue is a few seconds deep, more than they allow."""


@pytest.fixture(scope="module")
def hx() -> Iterator[Stack]:
    with stack(
        sim_env={"SIM_TTFT_MS": "1000"},
        worker_env={"ORCH_CONCURRENCY": "4"},
        GATEWAY_MAX_CONCURRENT_RUNS=1000,
        GATEWAY_RATE_LIMIT_RPM=100_000,
        GATEWAY_MAX_BACKLOG=8,
    ) as running:
        yield running


async def ask(http: httpx.AsyncClient, n: int) -> httpx.Response:
    timeout_s = SHORT_TIMEOUT_S if n % 2 else TIMEOUT_S
    body = {"question": f"What is Hubble? ({n})", "options": {"timeout_s": timeout_s}}
    return await http.post("/v1/ask", json=body)


def rejections(metrics: str) -> Counter[str]:
    counted: Counter[str] = Counter()
    for reason, value in re.findall(
        r'^hypereyes_gateway_rejections_total\{[^}]*reason="(\w+)"[^}]*\} (\S+)$', metrics, re.M
    ):
        counted[reason] += int(float(value))
    return counted


async def test_overload_is_refused_with_retry_after_and_admitted_runs_complete(
    hx: Stack,
) -> None:
    async with httpx.AsyncClient(base_url=hx.gateway, headers=hx.headers(), timeout=120) as http:
        asks = []
        for n in range(ARRIVALS_PER_S * SECONDS):  # an open loop: arrivals don't wait
            asks.append(asyncio.create_task(ask(http, n)))
            await asyncio.sleep(1 / ARRIVALS_PER_S)
        answers = await asyncio.gather(*asks)
        metrics = (await http.get("/metrics")).text

    statuses = Counter(answer.status_code for answer in answers)
    assert set(statuses) <= {200, 429, 503}, statuses
    admitted = [answer.json() for answer in answers if answer.status_code == 200]
    refused = [answer for answer in answers if answer.status_code != 200]
    assert admitted and refused, statuses  # several times its capacity: some of each
    for run in admitted:
        assert run["status"] == "completed", run
    for answer in refused:
        assert int(answer.headers["Retry-After"]) >= 1, answer.headers
        assert answer.json()["error"]["message"], answer.text
    counted = rejections(metrics)
    assert sum(counted.values()) == len(refused), (counted, statuses)
    assert counted["backlog"] > 0 and counted["deadline"] > 0, counted
