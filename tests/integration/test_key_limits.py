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
    limits = Limits(connection, rpm=rpm, max_runs=1, max_pixels=10**9, run_ttl_s=3600)
    decisions = [await limits.request("key") for _ in range(rpm + 1)]
    assert all(d.allowed for d in decisions[:rpm])
    assert not decisions[-1].allowed and decisions[-1].retry_after_s >= 1
    assert (await limits.request("another key")).allowed  # budgets are per key


async def test_run_slots_free_up_when_runs_end_and_only_then(connection: Redis) -> None:
    limits = Limits(connection, rpm=60, max_runs=2, max_pixels=10**9, run_ttl_s=3600)
    done: set[str] = set()

    async def finished(run_ids: list[str]) -> set[str]:
        return done & set(run_ids)

    assert (await limits.start_run("key", "a", 1, finished)).allowed
    assert (await limits.start_run("key", "b", 1, finished)).allowed
    full = await limits.start_run("key", "c", 1, finished)
    assert not full.allowed and full.retry_after_s >= 1
    done.add("a")  # the caller's view: run a has ended
    assert (await limits.start_run("key", "c", 1, finished)).allowed
    await limits.end_run("key", "b")
    assert (await limits.start_run("key", "d", 1, finished)).allowed
    # A slot is held for as long as the run's record lives (however long it waits in the
    # queue, whatever its own timeout), not on a timer from admission.
    now_s = int((await connection.time())[0])
    held: list[tuple[bytes, float]] = await connection.zrange(  # type: ignore[assignment]
        "hx:limit:runs:{key}", 0, -1, withscores=True
    )
    assert sorted(m for m, _ in held) == [b"c", b"d"]
    assert all(abs(score / 1000 - (now_s + 3600)) < 5 for _, score in held)


async def test_a_keys_runs_in_flight_are_bounded_in_pixels_together(connection: Redis) -> None:
    limits = Limits(connection, rpm=60, max_runs=8, max_pixels=100, run_ttl_s=3600)
    done: set[str] = set()

    async def finished(run_ids: list[str]) -> set[str]:
        return done & set(run_ids)

    assert (await limits.start_run("key", "a", 60, finished)).allowed
    over = await limits.start_run("key", "b", 50, finished)  # 110 together
    assert not over.allowed and over.limit == "pixels" and over.retry_after_s >= 1
    assert (await limits.start_run("key", "b", 40, finished)).allowed  # 100: within
    assert (await limits.start_run("other key", "c", 90, finished)).allowed  # per key
    done.add("a")  # its pixels are freed with its slot
    assert (await limits.start_run("key", "d", 60, finished)).allowed
    await limits.end_run("key", "b")
    assert (await limits.start_run("key", "e", 40, finished)).allowed
    held = await connection.hgetall("hx:limit:pixels:{key}")
    assert held == {b"d": b"60", b"e": b"40"}
