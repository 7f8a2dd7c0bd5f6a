"""The gateway's per-key limits on a real Redis: the GCRA rate and the run slots."""

from collections.abc import AsyncIterator

import pytest
import redis
from redis.asyncio import Redis

from hypereyes_gateway.limits import Limits


@pytest.fixture
async def connection(redis_sync: redis.Redis, redis_url: str) -> AsyncIterator[Redis]:
    client = Redis.from_url(redis_url)
    yield client
    await client.aclose()


@pytest.mark.parametrize("rpm", [7, 60, 90])  # 8571.4, 1000 and 666.7 ms between requests
async def test_a_minutes_budget_comes_as_a_burst_then_waits(connection: Redis, rpm: int) -> None:
    limits = Limits(connection, rpm=rpm, max_runs=1)
    decisions = [await limits.request("key") for _ in range(rpm + 1)]
    assert all(d.allowed for d in decisions[:rpm])
    assert not decisions[-1].allowed and decisions[-1].retry_after_s >= 1
    assert (await limits.request("another key")).allowed  # budgets are per key


async def test_run_slots_free_up_when_runs_finish(connection: Redis) -> None:
    limits = Limits(connection, rpm=60, max_runs=2)
    done: set[str] = set()

    async def finished(run_ids: list[str]) -> set[str]:
        return done & set(run_ids)

    assert (await limits.start_run("key", "a", 60, finished)).allowed
    assert (await limits.start_run("key", "b", 60, finished)).allowed
    full = await limits.start_run("key", "c", 60, finished)
    assert not full.allowed and full.retry_after_s >= 1
    done.add("a")  # the caller's view: run a has ended
    assert (await limits.start_run("key", "c", 60, finished)).allowed
    await limits.end_run("key", "b")
    assert (await limits.start_run("key", "d", 60, finished)).allowed
