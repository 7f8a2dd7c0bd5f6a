"""What a client waiting on a run sees when Redis loses the run's record: its machine
crashed, and Redis came back without the last writes (here, without any). The client is
told so at once — a 503 to ask again, or a stream's last event — and nothing hangs."""

import asyncio
import json
import shutil
from pathlib import Path

import httpx
import pytest
import redis.asyncio as aioredis

from hypereyes_harness.stack import Stack, stack
from hypereyes_harness.supervisor import RedisServer
from hypereyes_orchestrator.store import RunStore
from tests.chaos.checker import run_ids
from tests.sse import frames
from tests.waits import eventually

QUESTION = "When was the Eiffel Tower built?"


async def running(url: str, count: int) -> bool:
    client = aioredis.Redis.from_url(url)
    try:
        store = RunStore(client)
        statuses = [await store.status(run_id) for run_id in await run_ids(client)]
        return statuses.count("running") >= count
    finally:
        await client.aclose()


@pytest.mark.procs
async def test_a_client_waiting_on_a_run_whose_record_is_lost_is_told_to_ask_again(
    tmp_path: Path,
) -> None:
    server = RedisServer(tmp_path / "redis")
    server.start()
    try:
        with stack(redis=server.url, sim_env={"SIM_TTFT_MS": "2000"}) as hx:  # runs of ~6 s
            await _lost(server, hx)
    finally:
        server.stop()


async def _lost(server: RedisServer, hx: Stack) -> None:
    """The record lost under two waiting clients: a plain ask and a stream."""
    async with httpx.AsyncClient(base_url=hx.gateway, headers=hx.headers(), timeout=60) as http:
        sync = asyncio.create_task(http.post("/v1/ask", json={"question": QUESTION}))
        body = {"question": QUESTION, "options": {"stream": True}}
        async with http.stream("POST", "/v1/ask", json=body) as stream:
            events = frames(stream)
            event, _, data = await anext(events)
            assert event == "run.queued"
            run_id = json.loads(data)["id"]
            # The stream waits on live events (its catch-up from the record is behind it:
            # a crash during that read is a store failure, resumable, not a lost run).
            while event != "model.output":
                event, _, data = await anext(events)
            await eventually(lambda: running(server.url, 2), timeout_s=20, what="2 runs")

            server.kill()  # the machine crashed; Redis comes back with nothing
            shutil.rmtree(server.folder)
            server.start()

            rest = [(e, d) async for e, _, d in events]
        assert rest[-1][0] == "stream.error", rest
        assert "gone from the service's store" in json.loads(rest[-1][1])["message"]
        answer = await asyncio.wait_for(sync, timeout=30)
        assert answer.status_code == 503 and answer.headers["retry-after"] == "1"
        assert "submit the question again" in answer.json()["error"]["message"]
        assert (await http.get(f"/v1/runs/{run_id}")).status_code == 404

        metrics = (await http.get("/metrics")).text
        assert "hypereyes_gateway_runs_lost_total 2.0" in metrics
        # The service goes on: the next ask is answered.
        again = await http.post("/v1/ask", json={"question": QUESTION})
        assert again.status_code == 200 and again.json()["status"] == "completed"
