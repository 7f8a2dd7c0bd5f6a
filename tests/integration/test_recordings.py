"""Recorded evaluations belong to the key that recorded them: another key's replay or
record of the same namespace never reads or writes them; a key lists its recordings,
their bytes count against its budget, and forgetting one (the API, `hypereyes eval
forget`) deletes them. On the whole stack as real processes."""

import asyncio
import base64
import sys
from asyncio.subprocess import PIPE
from collections.abc import Iterator

import httpx
import pytest
from redis.asyncio import Redis

from demo.mosaics import HERE, MOSAICS
from hypereyes.stored import BYTES_KEY
from hypereyes_api.events import ToolFinished
from hypereyes_harness.procs import ROOT
from hypereyes_harness.stack import Stack, stack
from hypereyes_orchestrator.client import OrchestratorClient

MOSAIC = MOSAICS[0]
MISSED = "replay mode: this search is not in the cache"


@pytest.fixture(scope="module")
def hx() -> Iterator[Stack]:
    with stack() as running:
        yield running


async def searched(
    http: httpx.AsyncClient, runs: OrchestratorClient, key: dict[str, str], mode: str
) -> list[str | None]:
    """Ask with the namespace `bench` in `mode`; each search's error (None: it found)."""
    image = base64.b64encode((HERE / MOSAIC.file).read_bytes()).decode()
    cache = {"mode": mode, "namespace": "bench", "owner": "someone-else"}
    body = {
        "question": MOSAIC.question,
        "images": [{"data": image}],
        "options": {"search_cache": cache},
    }
    answer = await http.post("/v1/ask", json=body, headers=key)
    assert answer.status_code == 200, answer.text
    outcomes = [
        "cache_miss" if outcome.error and outcome.error.startswith(MISSED) else outcome.error
        async for event in runs.events(answer.json()["id"])
        if isinstance(event.data, ToolFinished)
        for outcome in event.data.searches
    ]
    assert outcomes
    return outcomes


async def test_a_namespace_is_its_keys_own_listed_counted_and_forgotten(
    hx: Stack, runs: OrchestratorClient
) -> None:
    one, two = hx.headers(0), hx.headers(1)
    async with httpx.AsyncClient(base_url=hx.gateway, timeout=120) as http:
        assert set(await searched(http, runs, one, "record")) == {None}
        # Key two replays the same name: its own namespace, empty (it can't probe one's).
        assert set(await searched(http, runs, two, "replay")) == {"cache_miss"}
        # Key two records into the same name: one's recording is untouched by it.
        assert set(await searched(http, runs, two, "record")) == {None}
        assert set(await searched(http, runs, one, "replay")) == {None}
        listed = (await http.get("/v1/recordings", headers=one)).json()["recordings"]
        assert [r["namespace"] for r in listed] == ["bench"]
        assert listed[0]["searches"] >= 1 and listed[0]["bytes"] > 0
        redis = Redis.from_url(hx.redis_url)
        try:
            ledger = BYTES_KEY.format(hx.key_id(0))
            assert int(await redis.hget(ledger, "rec:bench") or 0) == listed[0]["bytes"]
            # Forgotten by the CLI, as an evaluator would.
            env = {"HYPEREYES_API_KEY": hx.keys[0], "PATH": "/usr/bin:/bin"}
            argv = [sys.executable, "-m", "hypereyes_cli", "eval", "forget", "bench"]
            argv += ["--base-url", hx.gateway]
            proc = await asyncio.create_subprocess_exec(
                *argv, cwd=ROOT, env=env, stdout=PIPE, stderr=PIPE
            )
            out, err = await asyncio.wait_for(proc.communicate(), timeout=60)
            assert proc.returncode == 0, err.decode()
            assert "forgot the recorded namespace 'bench'" in out.decode()
            assert await redis.hget(ledger, "rec:bench") is None
        finally:
            await redis.aclose()
        assert (await http.get("/v1/recordings", headers=one)).json() == {"recordings": []}
        assert set(await searched(http, runs, one, "replay")) == {"cache_miss"}
        # Key two's recording is still there, and a namespace one never had is a 404.
        assert set(await searched(http, runs, two, "replay")) == {None}
        missing = await http.delete("/v1/recordings/bench", headers=one)
        assert missing.status_code == 404 and "no recorded namespace" in missing.text
