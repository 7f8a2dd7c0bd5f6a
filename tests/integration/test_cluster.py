"""The whole stack on a 3-primary Redis Cluster (REDIS_CLUSTER=true): every kind of ask,
cancellation, the search cache, the global search cap and single-flight across adapter
replicas, the gateway's per-key limits, a worker killed mid-run; runs spread over the
shards, each run whole on one, the queue on one."""

import asyncio
import base64
import json
import os
import signal
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import openai
import pytest
import redis

from demo.mosaics import HERE as DEMO
from demo.mosaics import MOSAICS
from hypereyes.redis_client import create_redis
from hypereyes.settings import ServiceSettings
from hypereyes_gateway.auth import digest
from hypereyes_harness.procs import Processes, start_gateway, start_search_adapter
from hypereyes_harness.stack import Ports, StackSpec
from hypereyes_harness.supervisor import Process, free_port
from hypereyes_orchestrator.store import STREAM, WORKERS, events_key, run_id_of, run_key
from hypereyes_search.client import SearchClient, text
from tests.cluster import redis_cluster
from tests.sse import frames

KEY = "hx-cluster-key"
HEADERS = {"Authorization": f"Bearer {KEY}"}


@dataclass
class ClusterStack:
    nodes: list[str]
    gateway: str
    adapter: str
    start_worker: Callable[[], Process]
    workers: list[Process]


@pytest.fixture(scope="module")
def nodes() -> Iterator[list[str]]:
    with redis_cluster(3) as urls:
        yield urls


@pytest.fixture(scope="module")
def stack(nodes: list[str]) -> Iterator[ClusterStack]:
    spec = StackSpec(
        nodes[1],
        Ports.free(workers=2),
        common={"REDIS_CLUSTER": "true"},
        policy={"SIM_TTFT_MS": "400"},
        worker={"ORCH_HEARTBEAT_S": "0.2", "ORCH_VISIBILITY_TIMEOUT_S": "2"},
        gateway={
            "GATEWAY_RATE_LIMIT_RPM": "10000",
            "GATEWAY_MAX_CONCURRENT_RUNS": "100",
            "HYPEREYES_API_KEYS": digest(KEY),
        },
    )
    procs = Processes()

    def more() -> Process:
        worker = spec.worker_at(free_port())
        return procs.keep((worker.start(), worker.url))[0]

    with spec.running() as started:
        workers = [proc for proc in started if proc.name.startswith("orchestrator")]
        try:
            yield ClusterStack(nodes, spec.gateways[0].url, spec.adapters[0].url, more, workers)
        finally:
            procs.stop_all()


@pytest.fixture
async def http(stack: ClusterStack) -> AsyncIterator[httpx.AsyncClient]:
    async with httpx.AsyncClient(base_url=stack.gateway, headers=HEADERS, timeout=60) as client:
        yield client


async def test_the_cluster_client_waits_for_a_connection_and_never_opens_more(
    nodes: list[str],
) -> None:
    """50 slow commands at once through 2 connections: all done, never more than 2 open
    per node (and 1 more to the node the client learns the cluster's layout from); one
    that waits past REDIS_POOL_TIMEOUT_S is refused, not left hanging."""
    settings = ServiceSettings(
        REDIS_URL=nodes[0], REDIS_CLUSTER=True, REDIS_MAX_CONNECTIONS=2, REDIS_POOL_TIMEOUT_S=30
    )
    client = create_redis(settings, name="hx-bounded")
    peak = dict.fromkeys(nodes, 0)

    async def count() -> None:
        while True:
            for url in nodes:
                with redis.Redis.from_url(url) as node:
                    clients = node.client_list()
                peak[url] = max(peak[url], sum(c["name"] == "hx-bounded" for c in clients))
            await asyncio.sleep(0.01)

    counting = asyncio.create_task(count())
    try:
        popped = await asyncio.gather(*(client.blpop([f"hx:test:{i}"], 0.05) for i in range(50)))
    finally:
        counting.cancel()
    assert popped == [None] * 50
    startup, *others = nodes
    assert peak[startup] <= 3 and all(1 <= peak[url] <= 2 for url in others), peak
    await client.aclose()

    impatient = create_redis(settings.model_copy(update={"REDIS_POOL_TIMEOUT_S": 0.1}))
    waits = [impatient.blpop(["hx:test:a"], 1) for _ in range(3)]
    results = await asyncio.gather(*waits, return_exceptions=True)
    refused = [r for r in results if isinstance(r, redis.ConnectionError)]
    assert len(refused) == 1 and "no Redis connection came free" in str(refused[0]), results
    await impatient.aclose()


async def test_the_search_cap_and_single_flight_hold_across_replicas_on_a_cluster(
    nodes: list[str], serpapi_env: dict[str, str], fake_serpapi: str, processes: Processes
) -> None:
    """Two adapters on the cluster, 200 searches, a cap of 8: never more than 8 upstream at
    once, and the cap used; one search asked by every batch at once goes upstream once."""
    httpx.post(f"{fake_serpapi}/_control/config", json={"latency_ms": 100}).raise_for_status()
    env = {**serpapi_env, "REDIS_URL": nodes[2], "REDIS_CLUSTER": "true"}
    replicas = [
        processes.keep(start_search_adapter({**env, "SEARCH_MAX_INFLIGHT": "8"}))[1]
        for _ in range(2)
    ]
    batches = [[text("shared"), *(text(f"query {b}-{i}") for i in range(24))] for b in range(8)]
    clients = [SearchClient(url) for url in replicas]
    try:
        responses = await asyncio.gather(
            *(clients[b % 2].search(batch) for b, batch in enumerate(batches))
        )
    finally:
        await asyncio.gather(*(client.aclose() for client in clients))
    results = [result for response in responses for result in response.results]
    assert all(r.error is None and r.items for r in results), results
    stats = httpx.get(f"{fake_serpapi}/_control/stats").json()
    assert stats["queries"].count("shared") == 1, stats["queries"].count("shared")
    assert stats["requests"] == 1 + 8 * 24
    assert 6 <= stats["peak_inflight"] <= 8, stats["peak_inflight"]


async def test_a_keys_limits_hold_on_a_cluster(stack: ClusterStack, processes: Processes) -> None:
    """A key's concurrent runs and requests per minute, counted on the cluster: one run at
    a time, then three requests a minute; each refusal a 429 with Retry-After."""
    env = {
        "REDIS_URL": stack.nodes[0],
        "REDIS_CLUSTER": "true",
        "HYPEREYES_API_KEYS": digest(KEY),
        "GATEWAY_MAX_CONCURRENT_RUNS": "1",
        "GATEWAY_RATE_LIMIT_RPM": "3",
    }
    _, gateway = processes.keep(start_gateway(env))
    async with httpx.AsyncClient(base_url=gateway, headers=HEADERS, timeout=60) as http:
        body = {**mosaic_ask(0), "options": {"stream": True}}
        async with http.stream("POST", "/v1/ask", json=body) as stream:
            events = frames(stream)
            await until_started(events)
            refused = await http.post("/v1/ask", json={"question": "Who built it?"})
            assert refused.status_code == 429 and refused.headers["retry-after"], refused.text
            assert [event async for event, _, _ in events][-1] == "run.finished"
        accepted = await http.post("/v1/ask", json={"question": "Who built it?"})
        assert accepted.status_code == 200, accepted.text  # its slot is free again
        limited = await http.post("/v1/ask", json={"question": "Who built it?"})
        assert limited.status_code == 429 and limited.headers["retry-after"], limited.text
        assert "per minute" in limited.json()["error"]["message"], limited.text


def mosaic_ask(index: int = 0) -> dict[str, object]:
    mosaic = MOSAICS[index]
    data = base64.b64encode((DEMO / mosaic.file).read_bytes()).decode()
    return {"question": mosaic.question, "images": [{"data": data}]}


async def until_started(events: AsyncIterator[tuple[str, str, str]]) -> tuple[str, Any]:
    """Read a run's SSE stream up to its `run.started`: the run's id and that event."""
    run_id = ""
    async for event, _, data in events:
        if event == "run.queued":
            run_id = json.loads(data)["id"]
        if event == "run.started":
            return run_id, json.loads(data)
    raise AssertionError("the stream ended before its run started")


def node_keys(stack: ClusterStack) -> list[set[str]]:
    """The keys each primary holds."""
    held = []
    for url in stack.nodes:
        with redis.Redis.from_url(url) as node:
            held.append({bytes(k).decode() for k in node.scan_iter(count=1000)})
    return held


async def test_every_kind_of_ask_completes_on_a_cluster(
    stack: ClusterStack, http: httpx.AsyncClient
) -> None:
    answer = (await http.post("/v1/ask", json=mosaic_ask())).json()
    assert answer["status"] == "completed", answer
    assert answer["tool_invocations"] > 0, answer

    body = {**mosaic_ask(1), "options": {"stream": True}}
    async with http.stream("POST", "/v1/ask", json=body) as stream:
        events = [(event, event_id, data) async for event, event_id, data in frames(stream)]
    ids = [event_id for _, event_id, _ in events if event_id]
    assert ids == sorted(set(ids), key=lambda i: tuple(map(int, i.split("-")))), ids
    assert events[-1][0] == "run.finished"
    assert json.loads(events[-1][2])["status"] == "completed"

    chat = openai.AsyncOpenAI(base_url=f"{stack.gateway}/v1", api_key=KEY, max_retries=0)
    completion = await chat.chat.completions.create(
        model="hypereyes",
        messages=[{"role": "user", "content": "When was the Eiffel Tower built?"}],
    )
    assert completion.choices[0].finish_reason == "stop"
    assert completion.choices[0].message.content


async def test_a_repeated_ask_is_answered_from_the_cache_on_a_cluster(
    stack: ClusterStack, http: httpx.AsyncClient
) -> None:
    def hits() -> float:
        text = httpx.get(f"{stack.adapter}/metrics").text
        return sum(
            float(line.rsplit(" ", 1)[1])
            for line in text.splitlines()
            if line.startswith("hypereyes_search_cache_hits_total{")
        )

    before = hits()
    for _ in range(2):
        answer = (await http.post("/v1/ask", json=mosaic_ask(2))).json()
        assert answer["status"] == "completed", answer
    assert hits() > before


async def test_a_running_run_is_cancelled_on_a_cluster(
    stack: ClusterStack, http: httpx.AsyncClient
) -> None:
    body = {**mosaic_ask(0), "options": {"stream": True}}
    async with http.stream("POST", "/v1/ask", json=body) as stream:
        events = frames(stream)
        run_id, _ = await until_started(events)
        cancelled = await http.post(f"/v1/runs/{run_id}/cancel")
        assert cancelled.status_code == 200, cancelled.text
        rest = [(event, data) async for event, _, data in events]
    assert rest[-1][0] == "run.finished"
    assert json.loads(rest[-1][1])["status"] == "cancelled"


async def test_runs_spread_over_every_shard_each_whole_on_one_the_queue_on_one(
    stack: ClusterStack, http: httpx.AsyncClient
) -> None:
    questions = [f"When was the Eiffel Tower built? ({i})" for i in range(30)]
    answers = await asyncio.gather(*(http.post("/v1/ask", json={"question": q}) for q in questions))
    assert all(answer.status_code == 200 for answer in answers), {a.text for a in answers}
    ids = [answer.json()["id"] for answer in answers]
    assert all(answer.json()["status"] == "completed" for answer in answers)
    held = node_keys(stack)
    for run_id in ids:
        (shard,) = [keys for keys in held if run_key(run_id) in keys]
        assert events_key(run_id) in shard  # a run and its events: one script, one shard
    assert all(any(run_id_of(key) for key in keys) for keys in held), (
        "30 runs left a shard without one"
    )
    (queue,) = [keys for keys in held if STREAM in keys]
    assert WORKERS in queue


async def test_a_killed_workers_run_is_taken_over_on_a_cluster(
    stack: ClusterStack, http: httpx.AsyncClient
) -> None:
    body = {**mosaic_ask(0), "options": {"stream": True}}
    async with http.stream("POST", "/v1/ask", json=body) as stream:
        events = frames(stream)
        _, started = await until_started(events)
        starts = [started]
        pid = int(starts[0]["worker"].split("-")[-2])
        (victim,) = [w for w in stack.workers if w.popen.pid == pid]
        os.kill(pid, signal.SIGKILL)
        stack.workers.remove(victim)
        stack.workers.append(stack.start_worker())
        rest = [(event, json.loads(data)) async for event, _, data in events]
    starts += [data for event, data in rest if event == "run.started"]
    assert [s["attempt"] for s in starts] == [1, 2], starts
    assert rest[-1][0] == "run.finished" and rest[-1][1]["status"] == "completed", rest[-1]
