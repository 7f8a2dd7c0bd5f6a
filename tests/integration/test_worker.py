"""Durable runs: real worker processes on a real Redis, with the search adapter on the demo
corpus and policy-sim, driven through `hypereyes_orchestrator.client`."""

import json
from collections.abc import AsyncIterator, Callable, Iterator

import httpx
import pytest
import redis
from redis.asyncio import Redis

from demo.mosaics import HERE, MOSAICS
from hypereyes.supervisor import Process
from hypereyes_orchestrator.api import RunEvent
from hypereyes_orchestrator.client import OrchestratorClient
from hypereyes_orchestrator.export import export_run
from tests.procs import start_policy_sim, start_search_adapter, start_worker
from tests.waits import eventually

MOSAIC = MOSAICS[0]  # two people: two regions
QUESTION = "Who are these two people, and what do they have in common?"
TURNS = [
    '<reason>Two portraits: search both.</reason><tool_call>{"name": "image_search", '
    '"arguments": {"image_id": "img_0", "area": [[0, 0, 0.5, 1], [0.5, 0, 1, 1]]}}</tool_call>',
    '<reason>Read about both.</reason><tool_call>{"name": "text_search", '
    '"arguments": {"input": ["Eileen Collins", "Grace Hopper"]}}</tool_call>',
    '<reason>Look closer at the first.</reason><tool_call>{"name": "image_search", '
    '"arguments": {"image_id": "img_1", "area": [[0.2, 0, 0.8, 0.5]]}}</tool_call>',
    "<reason>Enough.</reason><answer>Eileen Collins and Grace Hopper</answer>",
]


@pytest.fixture(scope="module")
def adapter(redis_url: str) -> Iterator[str]:
    proc, url = start_search_adapter({"REDIS_URL": redis_url})
    yield url
    proc.stop()


@pytest.fixture(scope="module")
def slow_script_sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Four scripted turns, each taking at least 0.4 s: time to act mid-run."""
    script = tmp_path_factory.mktemp("script") / "script.jsonl"
    script.write_text(json.dumps({"question": QUESTION, "turns": TURNS}) + "\n")
    env = {"SIM_POLICY": "script", "SIM_SCRIPT": str(script), "SIM_TTFT_MS": "400"}
    proc, url = start_policy_sim(env)
    yield f"{url}/v1"
    proc.stop()


@pytest.fixture(scope="module")
def heuristic_sim() -> Iterator[str]:
    proc, url = start_policy_sim({})
    yield f"{url}/v1"
    proc.stop()


WorkerFactory = Callable[..., tuple[Process, str]]


@pytest.fixture
def workers(redis_sync: redis.Redis, redis_url: str, adapter: str) -> Iterator[WorkerFactory]:
    """Start workers (`workers(policy_url, **env)`); all stopped after the test."""
    started: list[Process] = []

    def start(policy_url: str, **env: str | float) -> tuple[Process, str]:
        settings = {
            "REDIS_URL": redis_url,
            "POLICY_URL": policy_url,
            "SEARCH_URL": adapter,
            "POLICY_MAX_RETRIES": "0",
            "ORCH_HEARTBEAT_S": "0.2",
            "ORCH_VISIBILITY_TIMEOUT_S": "2",
            **{k: str(v) for k, v in env.items()},
        }
        proc, url = start_worker(settings)
        started.append(proc)
        return proc, url

    yield start
    for proc in started:
        proc.stop()


@pytest.fixture
async def redis_async(redis_sync: redis.Redis, redis_url: str) -> AsyncIterator[Redis]:
    connection = Redis.from_url(redis_url)
    yield connection
    await connection.aclose()


@pytest.fixture
def client(redis_async: Redis) -> OrchestratorClient:
    return OrchestratorClient(redis_async)


async def collect(client: OrchestratorClient, run_id: str, after: str = "0-0") -> list[RunEvent]:
    return [event async for event in client.events(run_id, after)]


async def turns_done(client: OrchestratorClient, run_id: str, n: int) -> None:
    async def done() -> bool:
        return (await client.get(run_id)).turns >= n

    await eventually(done, timeout_s=30, what=f"{n} turns checkpointed")


def image() -> bytes:
    return (HERE / MOSAIC.file).read_bytes()


async def test_a_run_goes_through_a_worker_and_its_events_tell_it(
    client: OrchestratorClient, workers: WorkerFactory, heuristic_sim: str
) -> None:
    _, worker_url = workers(heuristic_sim)
    run_id = await client.submit(MOSAIC.question, [image()], metadata={"key": "k1"})
    events = await collect(client, run_id)
    result = await client.wait(run_id)
    info = await client.get(run_id)
    assert info.status == result.status == "completed" and result.answer
    assert info.attempts == 1 and info.turns == 3 and info.request.metadata == {"key": "k1"}
    assert info.created_at <= (info.started_at or 0) <= (info.finished_at or 0)
    assert result.latency_ms.queue_ms >= 0 and result.latency_ms.total_ms >= (
        result.latency_ms.queue_ms + result.latency_ms.policy_ms + result.latency_ms.tools_ms
    )
    kinds = [e.type for e in events]
    turn = ["turn.started", "model.output", "tool.started", "tool.finished"]
    assert kinds == [
        "run.started",
        *turn,
        *turn,
        "turn.started",
        "model.output",
        "answer",
        "run.finished",
    ]
    assert events[0].data["attempt"] == 1
    assert events[-1].data["status"] == "completed" and "trajectory" not in events[-1].data
    regions = events[4].data["searches"]
    assert [s["target"] for s in regions] == ["img_1", "img_2"]  # both at once, in turn 0
    # A reader that reconnects with the last id it saw gets the rest, nothing twice.
    rest = await collect(client, run_id, after=events[5].id)
    assert [e.id for e in rest] == [e.id for e in events[6:]]
    metrics = httpx.get(f"{worker_url}/metrics").text
    assert 'hypereyes_runs_total{status="completed"} 1.0' in metrics
    assert "hypereyes_run_queue_wait_seconds_count 1.0" in metrics
    assert await client.workers() and (await client.backlog()).waiting == 0


async def test_a_killed_workers_run_is_resumed_by_another_without_losing_a_turn(
    client: OrchestratorClient, redis_async: Redis, workers: WorkerFactory, slow_script_sim: str
) -> None:
    first, _ = workers(slow_script_sim)
    run_id = await client.submit(QUESTION, [image()])
    await turns_done(client, run_id, 2)
    first.kill()  # SIGKILL in turn 2: no clean-up, its claim just stops being renewed
    workers(slow_script_sim)
    result = await client.wait(run_id)
    events = await collect(client, run_id)
    assert result.status == "completed" and result.answer == "Eileen Collins and Grace Hopper"
    assert [t.index for t in result.trajectory] == [0, 1, 2, 3]
    assert [t.raw for t in result.trajectory] == TURNS
    started = [e.data for e in events if e.type == "run.started"]
    assert [(s["attempt"], s["turn"]) for s in started] == [(1, 0), (2, 2)]
    turns = [e.data["turn"] for e in events if e.type == "turn.started"]
    assert turns in ([0, 1, 2, 2, 3], [0, 1, 2, 3])  # only the interrupted turn again
    assert (await client.get(run_id)).attempts == 2
    # The resumed conversation is the one an uninterrupted run has, byte for byte: crops
    # recut from the checkpoint, images re-encoded to the same data URLs.
    again = await client.submit(QUESTION, [image()])
    await client.wait(again)
    resumed = await export_run(redis_async, run_id)
    straight = await export_run(redis_async, again)
    assert resumed["messages"] == straight["messages"]
    assert [m["role"] for m in resumed["messages"]] == ["system", "user"] + [
        "assistant",
        "user",
    ] * 3 + ["assistant"]
    assert all("uuid" not in part for m in resumed["messages"][1:2] for part in m["content"])
