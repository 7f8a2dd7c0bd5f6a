"""Following many runs over one connection (`hypereyes_orchestrator.follow`), on a real
Redis: every follower gets every event once, in order, from wherever it starts; the
process's connections don't grow with its followers; a follower too slow for its buffer
is cut off, and resumes without a gap."""

import asyncio
from collections.abc import AsyncIterator

import pytest
import redis
from prometheus_client import REGISTRY
from redis.asyncio import BlockingConnectionPool, Redis

from hypereyes_api import events
from hypereyes_api.runs import RunResult
from hypereyes_orchestrator.follow import EventHub, TooSlow
from hypereyes_orchestrator.store import RunStore, live_channel, run_key
from tests.waits import eventually


@pytest.fixture
async def store(redis_sync: redis.Redis, redis_url: str) -> AsyncIterator[RunStore]:
    # As the services make theirs: a few connections, callers wait for one.
    pool = BlockingConnectionPool.from_url(redis_url, max_connections=8, timeout=10)
    connection = Redis(connection_pool=pool)
    yield RunStore(connection)
    await connection.aclose()


@pytest.fixture
async def hub(store: RunStore) -> AsyncIterator[EventHub]:
    async with EventHub(store) as hub:
        yield hub


@pytest.fixture
async def small_hub(store: RunStore) -> AsyncIterator[EventHub]:
    """Its followers may have only two events waiting."""
    async with EventHub(store, buffer=2) as hub:
        yield hub


WORKER = "worker-1"


async def running(store: RunStore, run_id: str) -> None:
    await store.redis.hset(
        run_key(run_id), mapping={"status": "running", "request": "{}", "owner": WORKER}
    )


async def write(store: RunStore, run_id: str, event: events.Event) -> str:
    """As the worker writes them: appended to the stream and published, in one script."""
    entry = await store.emit(run_id, WORKER, event)
    assert entry is not None
    if isinstance(event, events.RunFinished):
        await store.redis.hset(run_key(run_id), "status", event.status)
    return entry


def finished() -> events.RunFinished:
    return events.RunFinished.model_validate(
        RunResult.empty("cancelled", "ended"), from_attributes=True
    )


def _sample(name: str) -> float:
    return REGISTRY.get_sample_value(name) or 0.0


async def collect(hub: EventHub, run_id: str, after: str = "0-0") -> list[str]:
    return [event.id async for event in hub.follow(run_id, after)]


async def test_many_followers_share_one_reader_and_each_gets_every_event_once(
    store: RunStore, hub: EventHub, redis_sync: redis.Redis
) -> None:
    runs = [f"run_{n}" for n in range(20)]
    for run_id in runs:
        await running(store, run_id)
    early = {run_id: await write(store, run_id, events.TurnStarted(turn=0)) for run_id in runs}
    baseline = len(redis_sync.client_list())
    # 500 followers: 25 per run, some from the start, some from the entry written so far.
    followers = [
        asyncio.create_task(collect(hub, run_id, "0-0" if n % 2 else early[run_id]))
        for run_id in runs
        for n in range(25)
    ]

    async def all_following() -> bool:
        return hub.followed == len(runs)

    await eventually(all_following, timeout_s=10, what="every run followed")
    written = {run_id: [early[run_id]] for run_id in runs}
    for turn in range(1, 4):
        for run_id in runs:
            written[run_id].append(await write(store, run_id, events.TurnStarted(turn=turn)))
    for run_id in runs:
        written[run_id].append(await write(store, run_id, finished()))
    got = await asyncio.wait_for(asyncio.gather(*followers), timeout=30)
    for n, ids in enumerate(got):
        run_id, from_start = runs[n // 25], (n % 25) % 2 == 1
        assert ids == (written[run_id] if from_start else written[run_id][1:])
    # The followers added no connection of their own: the pool's few, whatever their number.
    assert len(redis_sync.client_list()) - baseline <= 8
    assert hub.followed == 0


async def test_a_finished_run_ends_at_once_wherever_it_is_resumed(
    store: RunStore, hub: EventHub
) -> None:
    await running(store, "run_done")
    first = await write(store, "run_done", events.TurnStarted(turn=0))
    last = await write(store, "run_done", finished())
    assert await collect(hub, "run_done") == [first, last]
    assert await collect(hub, "run_done", first) == [last]
    assert await collect(hub, "run_done", last) == []
    assert await collect(hub, "run_done", "18446744073709551615-0") == []


async def test_a_running_run_resumed_from_past_its_end_ends_with_it(
    store: RunStore, hub: EventHub
) -> None:
    await running(store, "run_past")
    await write(store, "run_past", events.TurnStarted(turn=0))
    past = "18446744073709551615-0"  # no id the run has written, nor will
    following = asyncio.create_task(collect(hub, "run_past", past))

    async def subscribed() -> bool:
        [(_, count)] = await store.redis.pubsub_numsub(live_channel("run_past"))
        return bool(count)

    await eventually(subscribed, timeout_s=10, what="the run's channel subscribed")
    await write(store, "run_past", events.TurnStarted(turn=1))
    await write(store, "run_past", finished())
    # Nothing past that id, and the end: as from that id once the run had ended.
    assert await asyncio.wait_for(following, timeout=10) == []
    assert await collect(hub, "run_past", past) == []


async def test_a_follower_too_slow_for_its_buffer_is_cut_off_and_resumes_without_a_gap(
    store: RunStore, small_hub: EventHub
) -> None:
    hub = small_hub
    await running(store, "run_slow")
    following = hub.follow("run_slow", "0-0")
    written = [await write(store, "run_slow", events.TurnStarted(turn=0))]
    taken = [(await anext(following)).id]  # then it stops reading while the run goes on

    async def queued() -> bool:
        return hub.followed == 1

    await eventually(queued, timeout_s=10, what="the run followed")
    cut_off = _sample("hypereyes_follow_cut_off_total")
    for turn in range(1, 5):
        written.append(await write(store, "run_slow", events.TurnStarted(turn=turn)))
    written.append(await write(store, "run_slow", finished()))
    with pytest.raises(TooSlow):
        async with asyncio.timeout(10):
            async for event in following:
                taken.append(event.id)
    resumed = await collect(hub, "run_slow", taken[-1])
    assert taken + resumed == written
    assert _sample("hypereyes_follow_cut_off_total") == cut_off + 1


async def test_events_published_while_the_connection_was_down_are_caught_up_from_the_stream(
    store: RunStore, hub: EventHub, redis_sync: redis.Redis
) -> None:
    await running(store, "run_cut")
    following = hub.follow("run_cut", "0-0")
    written = [await write(store, "run_cut", events.TurnStarted(turn=0))]
    taken = [(await anext(following)).id]
    # The hub's pub/sub connection is cut; what is published until it is back is lost
    # to the channel, not to the follower.
    resyncs = _sample("hypereyes_follow_resyncs_total")
    assert redis_sync.client_kill_filter(_type="pubsub") == 1
    for turn in range(1, 4):
        written.append(await write(store, "run_cut", events.TurnStarted(turn=turn)))
    written.append(await write(store, "run_cut", finished()))
    async with asyncio.timeout(10):
        taken += [event.id async for event in following]
    assert taken == written
    assert _sample("hypereyes_follow_resyncs_total") == resyncs + 1
