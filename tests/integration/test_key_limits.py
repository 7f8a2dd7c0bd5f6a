"""The gateway's per-key limits on a real Redis: the GCRA rate, the run slots and the
ledger of bytes stored."""

import asyncio
from collections.abc import AsyncIterator, Sequence

import pytest
import redis
from redis.asyncio import Redis

from hypereyes.stored import StoredBytes
from hypereyes_gateway.limits import Limits
from hypereyes_orchestrator.client import Ended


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

    async def finished(run_ids: Sequence[str]) -> Ended:
        return Ended(frozenset(done & set(run_ids)), frozenset())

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

    async def finished(run_ids: Sequence[str]) -> Ended:
        return Ended(frozenset(done & set(run_ids)), frozenset())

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


async def test_a_slot_whose_run_is_not_stored_yet_is_kept(connection: Redis) -> None:
    """Parallel submits: each takes its slot a few awaits before its run is stored. A run
    with no record yet is a submit on its way, not a run that ended: its slot is kept
    (until the submit's grace has passed)."""
    limits = Limits(connection, rpm=60, max_runs=8, max_pixels=10**9, run_ttl_s=3600)
    stored: set[str] = set()

    async def ended(run_ids: Sequence[str]) -> Ended:
        return Ended(frozenset(), frozenset(set(run_ids) - stored))

    decisions = await asyncio.gather(
        *(limits.start_run("key", f"run-{n}", 1, ended) for n in range(40))
    )
    assert sum(d.allowed for d in decisions) == 8
    assert await connection.zcard("hx:limit:runs:{key}") == 8
    # Past the grace, a slot with no record is an interrupted submit's: it is freed.
    allowed = [n for n, d in enumerate(decisions) if d.allowed]
    stale = f"run-{allowed[0]}"
    await connection.zincrby("hx:limit:runs:{key}", -61_000, stale)
    assert (await limits.start_run("key", "late", 1, ended)).allowed
    members = await connection.zrange("hx:limit:runs:{key}", 0, -1)
    assert stale.encode() not in members and len(members) == 8


async def test_stored_bytes_are_bounded_per_key_and_freed_on_expiry(connection: Redis) -> None:
    ledger = StoredBytes(connection)
    assert (await ledger.take("key", "run_a", 600, ttl_s=3600, max_bytes=1000)).allowed
    full = await ledger.take("key", "run_b", 500, ttl_s=3600, max_bytes=1000)
    assert not full.allowed and full.held_bytes == 600
    assert full.frees_in_s is not None and 3500 < full.frees_in_s <= 3600
    assert (await ledger.take("other key", "run_b", 500, ttl_s=3600, max_bytes=1000)).allowed
    # Taken in parallel, the budget is exact: 1000 bytes fit ten of 100 and no more.
    takes = await asyncio.gather(
        *(ledger.take("par", f"run_{n}", 100, ttl_s=3600, max_bytes=1000) for n in range(30))
    )
    assert sum(t.allowed for t in takes) == 10 and await ledger.held("par") == 1000
    # A recording is kept until deleted: counted whatever the total, never freed by time.
    assert (await ledger.take("key", "rec:ns", 1000, ttl_s=None)).allowed
    assert await ledger.held("key") == 1600
    never = await ledger.take("key", "run_c", 1, ttl_s=3600, max_bytes=1000)
    assert not never.allowed and never.frees_in_s is None
    assert await ledger.forget("key", "rec:ns") == 1000
    # An item's data expired: its bytes are freed with it (moved into the past here).
    await connection.zincrby("hx:limit:stored:{key}", -3_601_000, "run_a")
    assert await ledger.held("key") == 0
    assert await connection.exists("hx:limit:stored:{key}", "hx:limit:stored-bytes:{key}") == 0
