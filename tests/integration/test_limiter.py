"""The Redis lease semaphore itself, two "replicas" in one process, on a real Redis."""

import asyncio
from collections.abc import AsyncIterator

import pytest
from prometheus_client import REGISTRY

from hypereyes.redis_client import RedisClient, create_redis
from hypereyes.settings import ServiceSettings
from hypereyes_search.limiter import MAX_HANDOFFS, InflightLimiter, Overloaded
from tests.waits import eventually


@pytest.fixture
async def redis(redis_url: str, redis_sync: object) -> AsyncIterator[RedisClient]:
    client = create_redis(ServiceSettings(REDIS_URL=redis_url))
    yield client
    await client.aclose()


def limiter(redis: RedisClient, limit: int, **kw: float) -> InflightLimiter:
    return InflightLimiter(redis, limit=limit, lease_ttl_s=kw.get("ttl", 5), max_waiters=10_000)


async def test_the_cap_holds_across_replicas_and_neither_starves(redis: RedisClient) -> None:
    replicas = [limiter(redis, 4), limiter(redis, 4)]
    in_flight, peak, done = 0, 0, [0, 0]

    async def work(i: int) -> None:
        nonlocal in_flight, peak
        async with replicas[i % 2].slot(timeout_s=30):
            in_flight += 1
            peak = max(peak, in_flight)
            await asyncio.sleep(0.002)
            in_flight -= 1
        done[i % 2] += 1

    await asyncio.gather(*(work(i) for i in range(400)))
    assert peak == 4
    assert done == [200, 200]
    assert await redis.zcard(replicas[0].key) == 0


async def test_a_released_lease_is_handed_over_a_bounded_number_of_times(
    redis: RedisClient,
) -> None:
    one = limiter(redis, 1)
    leases: list[str] = []

    async def work() -> None:
        lease = await one.acquire(timeout_s=30)
        leases.append(lease)
        await asyncio.sleep(0)
        await one.release(lease)

    await asyncio.gather(*(work() for _ in range(3 * MAX_HANDOFFS)))
    # Handed over MAX_HANDOFFS times, then returned to Redis and taken anew.
    assert 2 <= len(set(leases)) <= 4


async def test_waiting_past_the_deadline_is_overloaded_and_leaks_nothing(
    redis: RedisClient,
) -> None:
    one = limiter(redis, 1)
    held = await one.acquire(timeout_s=1)
    with pytest.raises(Overloaded, match=r"no upstream slot freed within 0\.1 s"):
        await one.acquire(timeout_s=0.1)
    await one.release(held)
    assert await redis.zcard(one.key) == 0


async def test_a_cancelled_waiter_passes_on_a_lease_it_was_handed(redis: RedisClient) -> None:
    one = limiter(redis, 1)
    held = await one.acquire(timeout_s=1)
    doomed = asyncio.create_task(one.acquire(timeout_s=30))
    patient = asyncio.create_task(one.acquire(timeout_s=30))
    await asyncio.sleep(0.05)
    await one.release(held)  # handed to `doomed`, which is cancelled before it runs
    doomed.cancel()
    lease = await asyncio.wait_for(patient, 5)
    await one.release(lease)
    assert await redis.zcard(one.key) == 0
    assert one.held == 0


async def test_unrenewed_leases_expire(redis: RedisClient) -> None:
    dead = limiter(redis, 2, ttl=0.3)
    await dead.acquire(timeout_s=1)
    await dead.acquire(timeout_s=1)
    assert dead._renewer is not None
    dead._renewer.cancel()  # it stops renewing, as a killed replica would
    alive = limiter(redis, 2)
    lease = await alive.acquire(timeout_s=5)  # waits for the expiry, then reaps
    await alive.release(lease)


async def test_a_lease_reaped_after_a_stall_is_never_handed_over(redis: RedisClient) -> None:
    stalled = limiter(redis, 1, ttl=0.4)
    lease = await stalled.acquire(timeout_s=1)
    assert stalled._renewer is not None
    stalled._renewer.cancel()  # as if its event loop had stalled past the TTL
    await asyncio.sleep(0.5)
    other = limiter(redis, 1)
    taken = await other.acquire(timeout_s=5)  # reaps the expired lease: the one slot is its
    waiter = asyncio.create_task(stalled.acquire(timeout_s=5))
    await asyncio.sleep(0.05)
    await stalled.release(lease)  # must not pass the dead lease to the waiter
    await asyncio.sleep(0.2)
    assert not waiter.done()  # still waiting: the cap of 1 is held by `other`
    await other.release(taken)
    await stalled.release(await asyncio.wait_for(waiter, 5))
    assert await redis.zcard(stalled.key) == 0


async def test_a_held_lease_redis_lost_is_put_back_and_counts_again(redis: RedisClient) -> None:
    one = limiter(redis, 1, ttl=0.4)  # renewed every 0.1 s
    lease = await one.acquire(timeout_s=1)
    before = REGISTRY.get_sample_value("hypereyes_search_leases_put_back_total") or 0
    await redis.zrem(one.key, lease)  # as a Redis restart that lost its last writes does

    async def back() -> bool:
        return await redis.zscore(one.key, lease) is not None

    await eventually(back, timeout_s=5, what="the lost lease to be put back")
    assert REGISTRY.get_sample_value("hypereyes_search_leases_put_back_total") == before + 1
    other = limiter(redis, 1)
    with pytest.raises(Overloaded):  # the slot is counted as taken again
        await other.acquire(timeout_s=0.3)
    await one.release(lease)
    await other.release(await other.acquire(timeout_s=1))
    assert await redis.zcard(one.key) == 0
