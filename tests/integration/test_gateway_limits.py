"""Per-key limits and admission, decided before anything is queued: a one-run worker with
a slow policy, a gateway allowing 1 run per key, a backlog of 1 and 3 requests a minute.
The slow policy (1.5 s a turn) also lets a client cancel a run while it runs."""

import asyncio
import base64
import json
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from demo.mosaics import HERE, MOSAICS
from hypereyes_harness.stack import Stack, stack
from hypereyes_orchestrator.client import OrchestratorClient
from tests.waits import eventually


@pytest.fixture(scope="module")
def hx() -> Iterator[Stack]:
    with stack(
        sim_env={"SIM_TTFT_MS": "1500"},
        worker_env={"ORCH_CONCURRENCY": "1"},
        GATEWAY_MAX_CONCURRENT_RUNS=1,
        GATEWAY_MAX_BACKLOG=1,
        GATEWAY_RATE_LIMIT_RPM=3,
    ) as running:
        yield running


async def test_limits_answer_429_with_retry_after_and_queue_nothing(
    hx: Stack, runs: OrchestratorClient
) -> None:
    image = base64.b64encode((HERE / MOSAICS[0].file).read_bytes()).decode()
    body = {"question": MOSAICS[0].question, "images": [{"data": image}]}
    async with httpx.AsyncClient(base_url=hx.gateway, timeout=60) as http:
        one, two = hx.headers(0), hx.headers(1)
        first = asyncio.create_task(http.post("/v1/ask", json=body, headers=one))

        async def running() -> bool:
            return (await runs.backlog()).running == 1

        await eventually(running, timeout_s=30, what="the first run to start")
        # Key one has a run going: its limit of 1 run at once.
        busy = await http.post("/v1/ask", json=body, headers=one)
        assert busy.status_code == 429 and "runs at once" in busy.json()["error"]["message"]
        assert int(busy.headers["retry-after"]) >= 1
        # Key two queues one run behind it: the backlog is then full for everyone.
        second = asyncio.create_task(http.post("/v1/ask", json=body, headers=two))

        async def waiting() -> bool:
            return (await runs.backlog()).waiting == 1

        await eventually(waiting, timeout_s=30, what="the second run to wait")
        full = await http.post("/v1/ask", json=body, headers=two)
        assert full.status_code == 429 and "busy" in full.json()["error"]["message"]
        assert int(full.headers["retry-after"]) >= 1
        # Key two's third request this minute is its last; the fourth is refused by its
        # rate, before its body is even looked at.
        assert (await http.post("/v1/ask", json={"question": ""}, headers=two)).status_code == 422
        over = await http.post("/v1/ask", json={"question": ""}, headers=two)
        assert over.status_code == 429 and "requests per minute" in over.json()["error"]["message"]
        assert int(over.headers["retry-after"]) >= 1
        assert (await runs.backlog()).waiting == 1  # nothing more was queued
        finished = [(await first).json(), (await second).json()]
    assert [f["status"] for f in finished] == ["completed", "completed"]


async def test_a_running_run_is_cancelled_through_the_gateway(hx: Stack) -> None:
    body = {"question": MOSAICS[0].question, "options": {"stream": True}}
    headers = hx.headers(2)  # a key of its own: the limits test used up the others'
    kinds: list[str] = []
    finished: dict[str, Any] = {}
    async with httpx.AsyncClient(base_url=hx.gateway, headers=headers, timeout=60) as http:
        async with http.stream("POST", "/v1/ask", json=body) as stream:
            assert stream.status_code == 200
            run_id = stream.headers["x-run-id"]
            async for line in stream.aiter_lines():
                if line.startswith("event: "):
                    kinds.append(line.removeprefix("event: "))
                    if kinds == ["run.queued", "run.started", "turn.started"]:
                        # Turn 0 waits on the policy (1.5 s): a follow-up in its session
                        # is refused, saying why; then cancel the run, once.
                        session = (await http.get(f"/v1/runs/{run_id}")).json()["session_id"]
                        follow = {"question": "And then?", "session_id": session}
                        busy = await http.post("/v1/ask", json=follow)
                        assert busy.status_code == 409, busy.text
                        assert f"(run {run_id}) is still being answered" in busy.text
                        cancelling = await http.post(f"/v1/runs/{run_id}/cancel")
                        assert cancelling.status_code == 200
                        assert cancelling.json()["status"] == "running"
                elif line.startswith("data: ") and kinds[-1:] == ["run.finished"]:
                    finished = json.loads(line.removeprefix("data: "))
        run = (await http.get(f"/v1/runs/{run_id}", params={"trajectory": "true"})).json()
    assert kinds == ["run.queued", "run.started", "turn.started", "run.finished"]  # no output
    assert finished["status"] == "cancelled" and finished["tool_rounds"] == 0
    assert finished["error"] == "cancelled by the client"
    assert run["status"] == "cancelled" and run["trajectory"] == []  # stopped inside turn 0
