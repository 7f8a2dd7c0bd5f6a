"""Durable runs: real worker processes on a real Redis, with the search adapter on the demo
corpus and policy-sim (processes too: `adapter` and `heuristic_sim` from `tests/conftest.py`),
driven through `hypereyes_orchestrator.client`."""

import asyncio
import base64
import functools
import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
import redis
from redis.asyncio import Redis

from demo.mosaics import HERE, MOSAICS
from hypereyes.images import content_hash
from hypereyes.imagestore import ImageStore
from hypereyes_api.events import (
    EVENT,
    RunError,
    RunEvent,
    RunFinished,
    RunStarted,
    ToolFinished,
    ToolStarted,
    TurnStarted,
)
from hypereyes_api.runs import RunRequest
from hypereyes_harness.procs import Processes, start_policy_sim, start_worker
from hypereyes_harness.supervisor import Process, RedisServer
from hypereyes_orchestrator.client import OrchestratorClient, RunNotFound
from hypereyes_orchestrator.export import export_run
from hypereyes_orchestrator.store import (
    STREAM,
    SUBMIT_INTERRUPTED,
    SUBMITTING,
    RunStore,
    events_key,
    run_key,
)
from tests.balancer import Balancer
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
def slow_script_sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Four scripted turns, each taking at least 0.4 s: time to act mid-run."""
    script = tmp_path_factory.mktemp("script") / "script.jsonl"
    script.write_text(json.dumps({"question": QUESTION, "turns": TURNS}) + "\n")
    env = {"SIM_POLICY": "script", "SIM_SCRIPT": str(script), "SIM_TTFT_MS": "400"}
    proc, url = start_policy_sim(env)
    yield f"{url}/v1"
    proc.stop()


CLI = [sys.executable, "-m", "hypereyes_orchestrator.cli"]
WorkerFactory = Callable[..., tuple[Process, str]]


@pytest.fixture
def workers(
    redis_sync: redis.Redis, redis_url: str, adapter: str, processes: Processes
) -> WorkerFactory:
    """Start workers (`workers(policy_url, **env)`); all stopped after the test."""

    def start(policy_url: str, **env: str | float) -> tuple[Process, str]:
        settings = {
            "REDIS_URL": redis_url,
            "POLICY_URL": policy_url,
            "SEARCH_URL": adapter,
            "POLICY_RETRY_S": "0",
            "ORCH_HEARTBEAT_S": "0.2",
            "ORCH_VISIBILITY_TIMEOUT_S": "2",
            **{k: str(v) for k, v in env.items()},
        }
        return processes.keep(start_worker(settings))

    return start


@pytest.fixture
def client(redis_async: Redis) -> OrchestratorClient:
    return OrchestratorClient(redis_async)


async def collect(client: OrchestratorClient, run_id: str, after: str = "0-0") -> list[RunEvent]:
    return [event async for event in client.events(run_id, after)]


async def turns_done(client: OrchestratorClient, run_id: str, n: int) -> None:
    async def done() -> bool:
        return (await client.get(run_id)).turns >= n

    await eventually(done, timeout_s=30, what=f"{n} turns checkpointed")


async def turn_started(
    client: OrchestratorClient, run_id: str, turn: int, timeout_s: float = 30
) -> None:
    """Follow the run's events until its turn `turn` has started (the policy is asked)."""
    async with asyncio.timeout(timeout_s):
        async for event in client.events(run_id):
            if isinstance(event.data, TurnStarted) and event.data.turn == turn:
                return
    raise AssertionError(f"{run_id} finished before its turn {turn} started")


def run_cli(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(  # noqa: PLW1510 (callers assert the exit status)
        [*CLI, *args], env=env, capture_output=True, text=True, timeout=60
    )


def image() -> bytes:
    return (HERE / MOSAIC.file).read_bytes()


async def test_a_run_goes_through_a_worker_and_its_events_tell_it(
    client: OrchestratorClient, redis_async: Redis, workers: WorkerFactory, heuristic_sim: str
) -> None:
    _, worker_url = workers(heuristic_sim)
    run_id = await client.submit(MOSAIC.question, [image()], metadata={"key": "k1"})
    events = await collect(client, run_id)
    # Every entry of the stream, as stored, is one of the event models (the client skips
    # what it can't read, so this is checked on the raw stream).
    stored: list[tuple[bytes, dict[bytes, bytes]]] = await redis_async.xrange(  # type: ignore[assignment]
        events_key(run_id)
    )
    assert [EVENT.validate_json(fields[b"data"]) for _, fields in stored] == [
        e.data for e in events
    ]
    assert [fields[b"type"].decode() for _, fields in stored] == [e.type for e in events]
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
    assert isinstance(events[0].data, RunStarted) and events[0].data.attempt == 1
    finished = events[-1].data
    assert isinstance(finished, RunFinished) and finished.status == "completed"
    planned = events[3].data
    assert isinstance(planned, ToolStarted) and planned.regions is not None
    assert [r.image_id for r in planned.regions] == ["img_1", "img_2"]
    searched = events[4].data
    assert isinstance(searched, ToolFinished)
    assert [s.target for s in searched.searches] == ["img_1", "img_2"]  # at once, in turn 0
    # A reader that reconnects with the last id it saw gets the rest, nothing twice.
    rest = await collect(client, run_id, after=events[5].id)
    assert [e.id for e in rest] == [e.id for e in events[6:]]
    metrics = httpx.get(f"{worker_url}/metrics").text
    assert 'hypereyes_runs_total{status="completed"} 1.0' in metrics
    assert "hypereyes_run_queue_wait_seconds_count 1.0" in metrics
    assert await client.workers() and (await client.backlog()).waiting == 0
    # The run's end counts in the queue's pace: runs ended per second, over the last minute
    # or since they began to end in it, at least one 10-second bucket.
    assert 0 < (await client.backlog()).drain_per_s <= 1 / 10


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
    started = [e.data for e in events if isinstance(e.data, RunStarted)]
    assert [(s.attempt, s.turn) for s in started] == [(1, 0), (2, 2)]
    turns = [e.data.turn for e in events if isinstance(e.data, TurnStarted)]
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


async def test_a_running_run_is_cancelled_mid_turn(
    client: OrchestratorClient, workers: WorkerFactory, slow_script_sim: str
) -> None:
    # Cancellations are read every heartbeat: 0.05 s here, well within a 0.4 s turn.
    workers(slow_script_sim, ORCH_HEARTBEAT_S=0.05)
    run_id = await client.submit(QUESTION, [image()])
    await turn_started(client, run_id, 1)  # turn 0 is done; turn 1 waits on the policy
    cancelling = await client.cancel(run_id)
    assert cancelling.status == "running" and cancelling.cancel_requested
    result = await client.wait(run_id)
    assert result.status == "cancelled" and result.error == "cancelled by the client"
    # It had begun, and it stopped in turn 1's policy call, three turns short of its answer.
    assert [t.raw for t in result.trajectory] == TURNS[:1]
    events = await collect(client, run_id)
    assert [e.type for e in events][-2:] == ["turn.started", "run.finished"]  # turn 1: no output
    assert isinstance(events[-1].data, RunFinished) and events[-1].data.status == "cancelled"
    assert (await client.cancel(run_id)).status == "cancelled"  # a second cancel: no change


async def test_a_queued_run_is_cancelled_at_once_and_never_started(
    client: OrchestratorClient, workers: WorkerFactory, heuristic_sim: str
) -> None:
    queued = await client.submit(MOSAIC.question, [image()])  # no worker is running
    info = await client.cancel(queued)
    assert info.status == "cancelled" and info.result is not None
    assert info.result.error == "cancelled before a worker started it"
    assert [e.type for e in await collect(client, queued)] == ["run.finished"]
    workers(heuristic_sim)
    later = await client.submit(MOSAIC.question, [image()])
    assert (await client.wait(later)).status == "completed"
    assert (await client.get(queued)).attempts == 0  # the worker never saw it
    with pytest.raises(RunNotFound):
        await client.cancel("run_never_submitted")
    with pytest.raises(RunNotFound):
        await client.get("run_never_submitted")


async def test_submitting_the_same_run_id_twice_queues_it_once(
    client: OrchestratorClient, workers: WorkerFactory, heuristic_sim: str
) -> None:
    first = await client.submit(MOSAIC.question, [image()], run_id="run_retried")
    again = await client.submit(MOSAIC.question, [image()], run_id="run_retried")
    assert first == again == "run_retried"
    assert (await client.backlog()).waiting == 1
    with pytest.raises(ValueError, match="run id"):
        await client.submit("Q?", run_id="no spaces allowed")


async def test_a_worker_that_shuts_down_hands_its_run_to_another_at_once(
    client: OrchestratorClient, workers: WorkerFactory, slow_script_sim: str
) -> None:
    slow_reclaim = {"ORCH_VISIBILITY_TIMEOUT_S": 120, "ORCH_DRAIN_TIMEOUT_S": 0}
    first, _ = workers(slow_script_sim, **slow_reclaim)
    run_id = await client.submit(QUESTION, [image()])
    await turns_done(client, run_id, 1)
    first.stop()  # SIGTERM: no time to drain, so it hands the run back
    workers(slow_script_sim, **slow_reclaim)
    # Without the hand-back the run would wait out the 120 s visibility timeout.
    result = await asyncio.wait_for(client.wait(run_id), timeout=60)
    assert result.status == "completed" and [t.raw for t in result.trajectory] == TURNS
    started = [e.data for e in await collect(client, run_id) if isinstance(e.data, RunStarted)]
    assert len({s.worker for s in started}) == 2
    assert (await client.get(run_id)).attempts == 1  # a hand-back is not a failed attempt


async def test_a_draining_worker_keeps_renewing_and_finishes_its_run(
    client: OrchestratorClient, workers: WorkerFactory, slow_script_sim: str
) -> None:
    # The rest of the run (3 turns of 0.4 s and more) outlasts the 1 s visibility timeout.
    env = {"ORCH_VISIBILITY_TIMEOUT_S": 1, "ORCH_DRAIN_TIMEOUT_S": 30}
    first, _ = workers(slow_script_sim, **env)
    run_id = await client.submit(QUESTION, [image()])
    await turns_done(client, run_id, 1)
    stopping = asyncio.create_task(asyncio.to_thread(first.stop))  # SIGTERM: drain
    workers(slow_script_sim, **env)  # ready to take over, if renewals stopped
    result = await client.wait(run_id)
    await stopping
    assert result.status == "completed" and [t.raw for t in result.trajectory] == TURNS
    started = [e.data for e in await collect(client, run_id) if e.type == "run.started"]
    assert len(started) == 1 and (await client.get(run_id)).attempts == 1


async def test_a_worker_runs_at_most_its_concurrency(
    client: OrchestratorClient, workers: WorkerFactory, slow_script_sim: str
) -> None:
    workers(slow_script_sim, ORCH_CONCURRENCY=2)
    ids = [await client.submit(QUESTION, [image()]) for _ in range(4)]

    async def all_finished() -> bool:
        return all([(await client.get(run_id)).result is not None for run_id in ids])

    await eventually(all_finished, timeout_s=60, what="four runs")
    infos = [await client.get(run_id) for run_id in ids]
    assert [info.status for info in infos] == ["completed"] * 4
    # The most runs at once, from when each started and ended (Redis's clock): reading
    # their statuses one by one could see a run end and the next start as an overlap.
    edges = sorted(
        (moment, step)
        for info in infos
        for moment, step in ((info.started_at, 1), (info.finished_at, -1))
        if moment is not None
    )
    running = [sum(step for _, step in edges[: n + 1]) for n in range(len(edges))]
    assert max(running) == 2


async def test_a_worker_that_lost_its_run_stops_and_the_run_is_finished_once(
    client: OrchestratorClient, redis_async: Redis, workers: WorkerFactory, slow_script_sim: str
) -> None:
    _, url = workers(slow_script_sim)
    run_id = await client.submit(QUESTION, [image()])
    await turns_done(client, run_id, 1)
    # As if the worker had stalled past the visibility timeout and another had taken over.
    await redis_async.hset(run_key(run_id), "owner", "another-worker")
    # It notices at its next renewal, or at its next write if that comes first, and stops;
    # the run, renewed by nobody, is reclaimed after the timeout (by this same worker) and
    # resumed from its checkpoint.
    result = await client.wait(run_id)
    assert result.status == "completed" and [t.raw for t in result.trajectory] == TURNS
    assert (await client.get(run_id)).attempts == 2
    metrics = httpx.get(f"{url}/metrics").text
    assert "hypereyes_runs_abandoned_total 1.0" in metrics
    assert "hypereyes_runs_reclaimed_total 1.0" in metrics
    fenced = [
        float(line.rpartition(" ")[2])
        for line in metrics.splitlines()
        if line.startswith("hypereyes_worker_fenced_writes_total{")
    ]
    assert sum(fenced) == 1.0, fenced  # which write found it out is a matter of timing


def script_sim(processes: Processes, ttft_ms: int, runs: dict[str, list[str]], folder: Path) -> str:
    """policy-sim replaying `runs` (question → turns), each turn taking `ttft_ms`."""
    script = folder / "script.jsonl"
    script.write_text(
        "".join(json.dumps({"question": q, "turns": t}) + "\n" for q, t in runs.items())
    )
    env = {"SIM_POLICY": "script", "SIM_SCRIPT": str(script), "SIM_TTFT_MS": str(ttft_ms)}
    return f"{processes.keep(start_policy_sim(env))[1]}/v1"


async def owner(redis_async: Redis, run_id: str) -> str | None:
    value = await redis_async.hget(run_key(run_id), "owner")
    return value.decode() if isinstance(value, bytes) else None


async def owned_by_other(redis_async: Redis, run_id: str, than: str | None) -> bool:
    return await owner(redis_async, run_id) not in (None, than)


async def test_a_paused_workers_runs_go_on_and_its_pauses_count_against_no_run(
    client: OrchestratorClient,
    redis_async: Redis,
    workers: WorkerFactory,
    processes: Processes,
    tmp_path: Path,
) -> None:
    """Paused past the visibility timeout, twice, in the same turn: each time the run is
    taken over (a strike), and each time the worker it was taken from, woken, finds it
    gone, writes nothing more into it, and takes the strike back. With two attempts
    allowed, the run would otherwise fail at the second take-over."""
    sim = script_sim(
        processes, 6000, {"Q?": ["<reason>Known.</reason><answer>A</answer>"]}, tmp_path
    )
    first, first_url = workers(sim, ORCH_MAX_ATTEMPTS=2)
    run_id = await client.submit("Q?", [])
    await eventually(
        lambda: owned_by_other(redis_async, run_id, None), timeout_s=30, what="the run started"
    )
    paused_owner = await owner(redis_async, run_id)
    second, second_url = workers(sim, ORCH_MAX_ATTEMPTS=2)
    for paused, paused_url in ((first, first_url), (second, second_url)):
        os.kill(paused.popen.pid, signal.SIGSTOP)
        try:
            await eventually(
                functools.partial(owned_by_other, redis_async, run_id, paused_owner),
                timeout_s=30,
                what="the paused worker's run taken over",
            )
            paused_owner = await owner(redis_async, run_id)
        finally:
            os.kill(paused.popen.pid, signal.SIGCONT)
        await eventually(
            functools.partial(refunded, paused_url), timeout_s=30, what="the woken worker's refund"
        )
    result = await client.wait(run_id)
    assert result.status == "completed" and result.answer == "A", result.error
    assert (await client.get(run_id)).attempts == 3
    for url in (first_url, second_url):
        metrics = httpx.get(f"{url}/metrics").text
        assert "hypereyes_runs_reclaimed_total 1.0" in metrics
        fenced = [
            float(line.rpartition(" ")[2])
            for line in metrics.splitlines()
            if line.startswith("hypereyes_worker_fenced_writes_total{")
        ]
    assert sum(fenced) == 1.0, fenced  # which write found it out is a matter of timing
    finished = [e for e in await collect(client, run_id) if isinstance(e.data, RunFinished)]
    assert len(finished) == 1


async def refunded(worker_url: str) -> bool:
    return "hypereyes_runs_refunded_total 1.0" in httpx.get(f"{worker_url}/metrics").text


async def test_a_worker_cut_off_from_redis_mid_turn_takes_back_the_strike_of_its_take_over(
    client: OrchestratorClient,
    redis_async: Redis,
    redis_url: str,
    workers: WorkerFactory,
    processes: Processes,
    tmp_path: Path,
) -> None:
    """Partitioned from Redis while its run waits on the policy, a worker can't write the
    turn that comes back: the run stops there, pending, and the worker lets it go. Another
    worker takes it over (a strike) and resumes it. The cut-off worker, reconnected, finds
    it taken and refunds the strike: it was alive, as a woken paused worker is, and the
    run was a bystander."""
    script = {"Q?": TURNS[1:]}
    sim = script_sim(processes, 3000, script, tmp_path)
    # The turn resumed takes long: the refund comes before it ends (which clears strikes).
    slow_sim = script_sim(processes, 8000, script, tmp_path)
    partition = Balancer([urlsplit(redis_url).port or 6379])
    with partition.running():
        _, cut_off_url = workers(sim, REDIS_URL=f"redis://127.0.0.1:{partition.port}")
        run_id = await client.submit("Q?", [])
        await turn_started(client, run_id, 0)
        cut_off = await owner(redis_async, run_id)
        partition.cut()
        try:
            workers(slow_sim)
            await eventually(
                functools.partial(owned_by_other, redis_async, run_id, cut_off),
                timeout_s=30,
                what="the run taken over",
            )
            await eventually(
                functools.partial(running_none, cut_off_url),
                timeout_s=30,
                what="the cut-off worker letting its run go",
            )
            taken_from = await redis_async.hget(run_key(run_id), "taken_from")
            assert json.loads(taken_from or "[]") == [cut_off]
        finally:
            partition.mend()
        await eventually(functools.partial(refunded, cut_off_url), timeout_s=30, what="the refund")
        assert int(await redis_async.hget(run_key(run_id), "strikes") or 0) == 0
        result = await client.wait(run_id)
    assert result.status == "completed", result.error
    assert [t.raw for t in result.trajectory] == TURNS[1:]


async def running_none(worker_url: str) -> bool:
    return "hypereyes_runs_active 0.0" in httpx.get(f"{worker_url}/metrics").text


async def test_a_run_that_takes_down_every_worker_fails_alone_and_the_runs_beside_it_go_on(
    client: OrchestratorClient,
    redis_async: Redis,
    workers: WorkerFactory,
    processes: Processes,
    tmp_path: Path,
) -> None:
    """A poison run: every worker that starts it dies at once (SIGKILL, as an image that
    runs it out of memory would), taking the runs it holds with it. The runs resumed with
    it die too, with no turn done; at their last strike each is tried alone, so the poison
    fails by itself (ORCH_MAX_ATTEMPTS) and the others complete."""
    search = (
        '<reason>r</reason><tool_call>{"name": "text_search", '
        '"arguments": {"input": ["Hubble"]}}</tool_call>'
    )
    turns = [search, search, "<reason>r</reason><answer>A telescope.</answer>"]
    runs = {"poison?": ["<reason>r</reason><answer>never</answer>"], "one?": turns, "two?": turns}
    sim = script_sim(processes, 700, runs, tmp_path)
    procs = {}

    def start() -> None:
        proc, url = workers(sim)
        procs[proc.popen.pid] = (proc, url)

    start()
    innocents = [await client.submit(q, []) for q in ("one?", "two?")]
    poison = await client.submit("poison?", [])
    killed: list[str] = []
    replacing: list[asyncio.Future[None]] = []

    async def kill_whoever_starts_it() -> None:
        while True:
            # A worker that takes it past its last attempt only fails it: it never runs it
            # (so never dies of it), though it owns it for that moment.
            held, attempts = await redis_async.hmget(run_key(poison), ["owner", "attempts"])
            name = held.decode() if isinstance(held, bytes) else None
            if name is not None and name not in killed and int(attempts or 0) <= 3:
                killed.append(name)
                proc, _ = procs.pop(int(name.rsplit("-", 2)[1]))
                proc.kill()
                replacing.append(asyncio.ensure_future(asyncio.to_thread(start)))
                await asyncio.shield(replacing[-1])
            await asyncio.sleep(0.02)

    killer = asyncio.create_task(kill_whoever_starts_it())
    try:
        poisoned = await asyncio.wait_for(client.wait(poison), timeout=90)
        others = [await asyncio.wait_for(client.wait(r), timeout=30) for r in innocents]
    finally:
        killer.cancel()  # and waited for, with the worker it was starting: none outlives the test
        await asyncio.gather(killer, *replacing, return_exceptions=True)
    assert poisoned.status == "failed" and poisoned.error is not None
    assert poisoned.error.startswith("no worker finished the run in 3 attempts"), poisoned.error
    assert len(killed) == 3  # it took down three workers, then no more
    assert [r.status for r in others] == ["completed"] * 2, [r.error for r in others]
    assert all(r.answer == "A telescope." for r in others)
    for run_id, result in zip(innocents, others, strict=True):
        # Each died beside it (once or twice: as the workers happen to take the runs), with
        # no turn done, then went on; its time queued ended when a worker first started it
        # (not at the take-overs). A worker killed the moment it took the poison may die
        # before it records taking this one too, so a middle start can be missing from the
        # stream, never from the count: the last start is the one that finished it.
        started = [e.data for e in await collect(client, run_id) if isinstance(e.data, RunStarted)]
        attempts = [s.attempt for s in started]
        assert attempts[0] == 1 and attempts == sorted(set(attempts))
        assert all(s.turn == 0 for s in started)
        info = await client.get(run_id)
        assert attempts[-1] == info.attempts and 2 <= info.attempts <= 3
        assert info.started_at is not None
        queued_ms = round((info.started_at - info.created_at) * 1000, 3)
        assert result.latency_ms.queue_ms == pytest.approx(queued_ms, abs=0.01)


async def test_runs_ride_out_redis_killed_and_restarted_on_its_append_only_file(
    workers: WorkerFactory, slow_script_sim: str, tmp_path: Path
) -> None:
    """Redis SIGKILLed mid-run, down for 3 s, then started again on its folder: it loads
    its append-only file (every acknowledged write is in it: a crash of Redis alone loses
    none; one of the machine, about a second's). The worker rides the gap out, and each run
    goes on from its last checkpoint and completes, its turns as an uninterrupted run's."""
    server = RedisServer(tmp_path / "redis")
    server.start()
    try:
        workers(slow_script_sim, REDIS_URL=server.url)
        before = Redis.from_url(server.url)
        client = OrchestratorClient(before)
        runs = [await client.submit(QUESTION, [image()]) for _ in range(3)]
        for run_id in runs:
            await turns_done(client, run_id, 1)
        server.kill()
        await before.aclose()
        await asyncio.sleep(3)  # down for longer than the visibility timeout (the fault itself)
        server.start()
        after = OrchestratorClient(Redis.from_url(server.url))
        results = [await asyncio.wait_for(after.wait(run_id), timeout=60) for run_id in runs]
        assert [r.status for r in results] == ["completed"] * 3, [r.error for r in results]
        assert all([t.raw for t in r.trajectory] == TURNS for r in results)
        attempts = [(await after.get(run_id)).attempts for run_id in runs]
        assert all(n <= 2 for n in attempts), attempts  # resumed at most once
    finally:
        server.stop()


async def test_runs_that_cannot_run_fail_with_a_reason(
    client: OrchestratorClient, redis_async: Redis, workers: WorkerFactory, heuristic_sim: str
) -> None:
    poisoned = await client.submit(MOSAIC.question, [image()])
    await redis_async.hset(run_key(poisoned), "strikes", 3)  # as if it took down 3 workers
    orphan_bytes = image() + b"\0"  # another sha256
    orphan = await client.submit(MOSAIC.question, [orphan_bytes])
    await redis_async.delete(ImageStore.key(content_hash(orphan_bytes)))
    broken = await client.submit("What is this?", [b"not an image"])
    unreadable = await client.submit(MOSAIC.question, [image()])
    await redis_async.hset(run_key(unreadable), "state", '{"version": 99}')  # a future layout
    workers(heuristic_sim)
    runs = (poisoned, orphan, broken, unreadable)
    results = [await client.wait(run_id) for run_id in runs]
    assert [r.status for r in results] == ["failed"] * 4
    assert results[0].error is not None
    assert results[0].error.startswith("no worker finished the run in 3 attempts")
    assert results[1].error is not None and "no longer in the image store" in results[1].error
    assert results[2].error is not None and results[2].error.startswith(
        "an input image can't be used"
    )
    assert results[3].error == "the run's request or checkpoint can't be read"
    errors = [e for e in await collect(client, broken) if e.type == "error"]
    assert [e.data.status for e in errors if isinstance(e.data, RunError)] == ["failed"]


async def test_finished_runs_export_as_chat_format_jsonl(
    client: OrchestratorClient,
    workers: WorkerFactory,
    heuristic_sim: str,
    redis_url: str,
    adapter: str,
    tmp_path: Path,
) -> None:
    workers(heuristic_sim)
    run_id = await client.submit(MOSAIC.question, [image()])
    result = await client.wait(run_id)
    out = tmp_path / "sft.jsonl"
    env = {**os.environ, "REDIS_URL": redis_url}
    exported = await asyncio.to_thread(
        run_cli, ["export", run_id, "run_unknown", "--out", str(out)], env
    )
    assert exported.returncode == 0, exported.stderr
    assert "skipped run_unknown: no such finished run" in exported.stderr
    assert "exported 1 of 2 runs" in exported.stderr
    (record,) = [json.loads(line) for line in out.read_text().splitlines()]
    assert record["id"] == run_id and record["metadata"]["status"] == "completed"
    assistant = [m["content"] for m in record["messages"] if m["role"] == "assistant"]
    assert assistant == [t.raw for t in result.trajectory]  # as generated, tags and all
    user = record["messages"][1]["content"]  # the JPEG as received, within the budget
    assert (
        user[0]["image_url"]["url"]
        == "data:image/jpeg;base64," + base64.b64encode(image()).decode()
    )
    crops = record["messages"][3]["content"]
    assert [p["type"] for p in crops] == ["image_url", "image_url", "text"]
    assert crops[0]["image_url"]["url"].startswith("data:image/png;base64,")
    # The same run in-process (`cli run`, no worker) writes the same conversation.
    local = tmp_path / "local.jsonl"
    ran = await asyncio.to_thread(
        run_cli,
        [
            "run",
            "--image",
            str(HERE / MOSAIC.file),
            "--question",
            MOSAIC.question,
            "--sft",
            str(local),
        ],
        {**env, "POLICY_URL": heuristic_sim, "SEARCH_URL": adapter},
    )
    assert ran.returncode == 0, ran.stderr
    assert json.loads(ran.stdout)["status"] == "completed"
    assert json.loads(local.read_text())["messages"] == record["messages"]


async def test_admission_reads_the_live_workers_and_the_backlog_in_one_go(
    client: OrchestratorClient, workers: WorkerFactory, heuristic_sim: str
) -> None:
    await client.submit(QUESTION, [image()])
    await client.submit(QUESTION, [image()])
    live, backlog = await client.admission()  # no worker yet: nothing alive, two waiting
    assert live == 0 and (backlog.waiting, backlog.running, backlog.drain_per_s) == (2, 0, 0)
    workers(heuristic_sim)

    async def drained() -> bool:
        live, backlog = await client.admission()
        return live == 1 and backlog.waiting == backlog.running == 0 and backlog.drain_per_s > 0

    await eventually(drained, timeout_s=60, what="the worker to take and end both runs")


async def test_strikes_fall_on_take_overs_and_failures_not_on_a_worker_resuming_its_own_run(
    redis_async: Redis,
) -> None:
    """The store's rule, on a real Redis: another worker starting a run still owned takes it
    over (a strike); its own owner starting it again (it left it when Redis failed under
    it) takes nothing; a worker whose task failed hands it back with a strike, once."""
    store = RunStore(redis_async)
    await store.ensure_group()
    run_id = await OrchestratorClient(redis_async).submit(QUESTION, [image()])
    entry = (await store.deliveries("w1", 1, block_ms=100))[0].entry

    async def strikes() -> int:
        return int(await redis_async.hget(run_key(run_id), "strikes") or 0)

    first = await store.start(run_id, "w1", entry)
    assert first is not None and not first.taken_over
    assert await store.strikes_if_taken_over(run_id, "w1") is None
    again = await store.start(run_id, "w1", entry)
    assert again is not None and not again.taken_over and await strikes() == 0

    assert await store.strikes_if_taken_over(run_id, "w2") == 0
    taken = await store.start(run_id, "w2", entry)
    assert taken is not None and taken.taken_over and await strikes() == 1

    assert await store.release(run_id, "w2", entry, idle_ms=10_000, why="failed")
    assert await strikes() == 2 and await owner(redis_async, run_id) is None
    after = await store.start(run_id, "w2", entry)  # the failure was counted once, at the release
    assert after is not None and not after.taken_over and await strikes() == 2


async def test_each_worker_a_run_was_taken_from_takes_back_its_own_strike_once(
    redis_async: Redis,
) -> None:
    """Taken from w1 (paused), then from w2 before w1 woke: two strikes. Each worker that
    turns out alive takes back the strike of its own take-over, in any order, once; a
    worker the run was never taken from takes back nothing."""
    store = RunStore(redis_async)
    await store.ensure_group()
    run_id = await OrchestratorClient(redis_async).submit(QUESTION, [image()])
    entry = (await store.deliveries("w1", 1, block_ms=100))[0].entry
    for worker in ("w1", "w2", "w3"):
        assert await store.start(run_id, worker, entry) is not None

    async def strikes() -> int:
        return int(await redis_async.hget(run_key(run_id), "strikes") or 0)

    assert await strikes() == 2
    assert await store.refund(run_id, "w1") and await strikes() == 1
    assert not await store.refund(run_id, "w1") and not await store.refund(run_id, "w3")
    assert await store.refund(run_id, "w2") and await strikes() == 0
    assert await redis_async.hget(run_key(run_id), "taken_from") is None
    for worker in ("w4", "w5"):  # taken over twice more: refunded the other way round
        assert await store.start(run_id, worker, entry) is not None
    assert await strikes() == 2
    assert await store.refund(run_id, "w4") and await store.refund(run_id, "w3")
    assert await strikes() == 0
    await redis_async.hset(run_key(run_id), mapping={"taken_from": "w9", "strikes": 1})
    assert await store.refund(run_id, "w9") and await strikes() == 0  # the older layout


async def test_a_run_an_interrupted_submit_left_unqueued_is_ended_saying_why(
    redis_async: Redis,
) -> None:
    """A submit stopped between creating its run and queueing its entry (its submitter
    killed, Redis lost) leaves a run queued that no entry will start, which would hold its
    key's run slot for a day. Once it is old enough, a worker's settle ends it failed,
    saying why; a whole submit leaves nothing to settle."""
    store = RunStore(redis_async)
    await store.ensure_group()
    request = RunRequest(question=QUESTION, images=[])
    assert await store.submit("whole", request, {})
    assert await redis_async.zcard(SUBMITTING) == 0
    await redis_async.zadd(SUBMITTING, {"half": 0})  # submit's first step, long ago
    await store._submit(keys=[run_key("half")], args=[request.model_dump_json(), 60])
    assert await store.settle_submits() == 1
    info = await store.info("half")
    assert info.status == "failed" and info.result is not None
    assert info.result.error == SUBMIT_INTERRUPTED
    finished = await collect(OrchestratorClient(redis_async), "half")
    assert [e.type for e in finished] == ["run.finished"]
    assert await store.status("whole") == "queued"
    assert await redis_async.zcard(SUBMITTING) == 0 and await store.settle_submits() == 0


async def test_a_run_has_one_entry_and_a_submit_left_half_done_is_queued_by_its_retry(
    redis_async: Redis,
) -> None:
    """A submit whose entry was never queued (it failed after creating the run) is queued
    by the same submit tried again, once; a second entry of a run starts nothing."""
    store = RunStore(redis_async)
    await store.ensure_group()
    request = RunRequest(question=QUESTION, images=[])
    await store._submit(keys=[run_key("half")], args=[request.model_dump_json(), 60])
    assert await store.status("half") == "queued"
    assert await store.submit("half", request, {})  # the retry queues it
    assert not await store.submit("half", request, {})  # and only once
    (delivery,) = await store.deliveries("w1", 10, block_ms=100)
    assert delivery.run_id == "half"

    added = await redis_async.xadd(STREAM, {"run": "half", "trace": "{}"})
    extra = added.decode() if isinstance(added, bytes) else added
    (stale,) = await store.deliveries("w2", 10, block_ms=100)
    assert stale.entry == extra and await store.start("half", "w2", extra) is None
    started = await store.start("half", "w1", delivery.entry)
    assert started is not None and not started.taken_over
