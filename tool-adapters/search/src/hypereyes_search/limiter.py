"""A global cap on upstream requests in flight, shared by every replica through Redis.

Each request in flight holds a lease: a member of the sorted set `hx:limit:search:inflight`
scored by its expiry (Redis server time, so replicas' clocks don't matter). A replica
renews its leases while it holds them; a replica that dies stops renewing, and its leases
are reaped `SEARCH_LEASE_TTL_S` later by the next acquirer. A held lease that Redis no
longer has (a restart lost its last writes: `appendfsync everysec` can lose about a second
of acknowledged ones; or it was reaped while its replica stalled) is put back at the next
renewal: its request is still in flight, so the count is true again within a quarter TTL.

Within a replica, waiters queue first-in first-out and only the head of the queue polls
Redis, so a thousand waiters cost one Redis call per poll tick. A released lease goes
straight to the next local waiter, without a round trip, while it is known to be alive
(renewed less than half a TTL ago) and at most `MAX_HANDOFFS` times; then it goes back to
Redis, and the local head waits for its next poll like any other replica's head, so no
replica keeps the slots to itself.
"""

import asyncio
import contextlib
import itertools
import logging
import time
import uuid
from collections import deque
from collections.abc import AsyncIterator
from dataclasses import dataclass

from hypereyes.redis_client import LUA_NOW_MS, RedisClient
from hypereyes_search import metrics

log = logging.getLogger(__name__)

DEFAULT_KEY = "hx:limit:search:inflight"
MAX_HANDOFFS = 16

_ACQUIRE = (
    LUA_NOW_MS
    + """
local ttl = tonumber(ARGV[2])
redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', now)
if redis.call('ZCARD', KEYS[1]) < tonumber(ARGV[1]) then
  redis.call('ZADD', KEYS[1], now + ttl, ARGV[3])
  redis.call('PEXPIRE', KEYS[1], ttl * 2)
  return 1
end
return 0
"""
)

# Renews the leases still present; answers 1 or 0 per lease, in order.
_RENEW = (
    LUA_NOW_MS
    + """
local ttl = tonumber(ARGV[1])
local alive = {}
for i = 2, #ARGV do
  local score = redis.call('ZSCORE', KEYS[1], ARGV[i])
  if score and tonumber(score) > now then
    redis.call('ZADD', KEYS[1], now + ttl, ARGV[i])
    alive[i - 1] = 1
  else
    alive[i - 1] = 0
  end
end
redis.call('PEXPIRE', KEYS[1], ttl * 2)
return alive
"""
)


# Adds the leases back, expiring a TTL from now.
_PUT_BACK = (
    LUA_NOW_MS
    + """
for i = 2, #ARGV do
  redis.call('ZADD', KEYS[1], now + tonumber(ARGV[1]), ARGV[i])
end
redis.call('PEXPIRE', KEYS[1], tonumber(ARGV[1]) * 2)
"""
)


class Overloaded(Exception):
    """No in-flight slot could be had: the queue is full or the wait ran out."""


@dataclass
class _Lease:
    confirmed_at: float
    """When Redis last confirmed it (monotonic): it is surely alive for a TTL after."""
    handoffs: int = 0


class _Waiter:
    __slots__ = ("lease", "woken")

    def __init__(self) -> None:
        self.woken = asyncio.Event()
        self.lease: str | None = None
        """Set when a releasing holder hands its lease over."""


class InflightLimiter:
    def __init__(
        self,
        redis: RedisClient,
        *,
        limit: int,
        lease_ttl_s: float,
        max_waiters: int,
        key: str = DEFAULT_KEY,
        poll_interval_s: float = 0.05,
    ) -> None:
        self._redis = redis
        self._limit = limit
        self._ttl_s = lease_ttl_s
        self._max_waiters = max_waiters
        self._key = key
        self._poll_s = poll_interval_s
        self._acquire_script = redis.register_script(_ACQUIRE)
        self._renew_script = redis.register_script(_RENEW)
        self._put_back_script = redis.register_script(_PUT_BACK)
        self._replica = uuid.uuid4().hex[:12]
        self._ids = itertools.count()
        self._held: dict[str, _Lease] = {}
        self._waiters: deque[_Waiter] = deque()
        self._renewer: asyncio.Task[None] | None = None
        self._background: set[asyncio.Task[None]] = set()
        metrics.INFLIGHT_LIMIT.set(limit)

    @property
    def key(self) -> str:
        return self._key

    @property
    def held(self) -> int:
        return len(self._held)

    @contextlib.asynccontextmanager
    async def slot(self, timeout_s: float) -> AsyncIterator[None]:
        """Hold one in-flight slot for the duration of the block."""
        lease = await self.acquire(timeout_s)
        try:
            yield
        finally:
            await self.release(lease)

    async def acquire(self, timeout_s: float) -> str:
        started = time.monotonic()
        try:
            if not self._waiters:
                lease = await self._try_acquire()
                if lease is not None:
                    return lease
            return await self._wait_in_queue(started + timeout_s, timeout_s)
        finally:
            metrics.QUEUE_WAIT.observe(time.monotonic() - started)

    async def _wait_in_queue(self, deadline: float, timeout_s: float) -> str:
        if len(self._waiters) >= self._max_waiters:
            raise Overloaded(f"{len(self._waiters)} searches are already queued; try later")
        waiter = _Waiter()
        self._waiters.append(waiter)
        metrics.QUEUE_LENGTH.set(len(self._waiters))
        try:
            while waiter.lease is None:
                # Cleared before trying, so a release during the attempt isn't lost.
                waiter.woken.clear()
                is_head = self._waiters[0] is waiter
                if is_head:
                    lease = await self._try_acquire()
                    if lease is not None:
                        if waiter.lease is not None:  # handed one meanwhile: keep one
                            await self.release(lease)
                        return waiter.lease or lease
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise Overloaded(
                        f"no upstream slot freed within {timeout_s:g} s "
                        f"({self._limit} in flight); try later"
                    )
                wait_s = min(remaining, self._poll_s) if is_head else remaining
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(wait_s):
                        await waiter.woken.wait()
            return waiter.lease
        except BaseException:
            if waiter.lease is not None:  # handed a lease it won't use (cancelled, say)
                self._pass_on_in_background(waiter.lease)
            raise
        finally:
            was_head = self._waiters[0] is waiter
            self._waiters.remove(waiter)
            metrics.QUEUE_LENGTH.set(len(self._waiters))
            if was_head:
                self._wake_head()

    def _wake_head(self) -> None:
        if self._waiters:
            self._waiters[0].woken.set()

    async def _try_acquire(self) -> str | None:
        lease = f"{self._replica}:{next(self._ids)}"
        asked_at = time.monotonic()
        try:
            granted = await self._acquire_script(
                keys=[self._key], args=[self._limit, int(self._ttl_s * 1000), lease]
            )
        except BaseException:  # it may have been granted with the answer lost: give it back
            self._release_in_background(lease)
            raise
        if not granted:
            return None
        self._held[lease] = _Lease(confirmed_at=asked_at)
        metrics.INFLIGHT.set(len(self._held))
        self._ensure_renewer()
        return lease

    async def release(self, lease: str) -> None:
        if self._hand_over(lease):
            return
        self._drop(lease)
        await self._redis.zrem(self._key, lease)
        # The local head is not woken: it takes the freed slot at its next poll, with the
        # same chance as other replicas' heads.

    def _hand_over(self, lease: str) -> bool:
        """Give a live `lease` to the first local waiter without one."""
        held = self._held.get(lease)
        fresh = held is not None and time.monotonic() - held.confirmed_at < self._ttl_s / 2
        if held is None or not fresh or held.handoffs >= MAX_HANDOFFS:
            return False
        for waiter in self._waiters:
            if waiter.lease is None:
                waiter.lease = lease
                held.handoffs += 1
                waiter.woken.set()
                return True
        return False

    def _drop(self, lease: str) -> None:
        self._held.pop(lease, None)
        metrics.INFLIGHT.set(len(self._held))

    def _pass_on_in_background(self, lease: str) -> None:
        if self._hand_over(lease):
            return
        self._drop(lease)
        self._release_in_background(lease)

    def _release_in_background(self, lease: str) -> None:
        task = asyncio.create_task(self._redis_release(lease))
        self._background.add(task)
        task.add_done_callback(self._background.discard)

    async def _redis_release(self, lease: str) -> None:
        try:
            await self._redis.zrem(self._key, lease)
        except Exception:  # it expires by itself within a TTL
            log.warning("could not release in-flight lease %s", lease, exc_info=True)
        self._wake_head()

    def _ensure_renewer(self) -> None:
        if self._renewer is None or self._renewer.done():
            self._renewer = asyncio.create_task(self._renew_forever(), name="lease-renewer")

    async def _renew_forever(self) -> None:
        """Keep held leases alive; ends by itself when none is held."""
        pause = self._ttl_s / 4
        while self._held:
            await asyncio.sleep(pause)
            pause = self._ttl_s / 4
            leases = list(self._held)
            if not leases:
                return
            asked_at = time.monotonic()
            try:
                alive = await self._renew_script(
                    keys=[self._key], args=[int(self._ttl_s * 1000), *leases]
                )
            except Exception:  # retried soon; meanwhile the leases are not handed over
                log.warning("could not renew %d in-flight leases", len(leases), exc_info=True)
                pause = min(0.25, pause)
                continue
            lost = []
            for lease, ok in zip(leases, alive, strict=True):
                held = self._held.get(lease)
                if held is None:
                    continue
                if ok:
                    held.confirmed_at = asked_at
                else:  # never handed over again: another may have had its slot meanwhile
                    held.handoffs = MAX_HANDOFFS
                    lost.append(lease)
            await self._put_back(lost)

    async def _put_back(self, leases: list[str]) -> None:
        """Count again the held leases Redis lost, while their requests are in flight."""
        still = [lease for lease in leases if lease in self._held]  # not released meanwhile
        if not still:
            return
        log.warning("%d in-flight leases held here were gone from Redis: put back", len(still))
        metrics.LEASES_PUT_BACK.inc(len(still))
        with contextlib.suppress(Exception):  # the next renewal tries again
            await self._put_back_script(keys=[self._key], args=[int(self._ttl_s * 1000), *still])
            # A lease released while it was being put back would hold a slot for nothing.
            released = [lease for lease in still if lease not in self._held]
            if released:
                await self._redis.zrem(self._key, *released)

    async def aclose(self) -> None:
        """Stop renewing and give back every lease still held."""
        if self._renewer is not None:
            self._renewer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._renewer
        if self._background:
            await asyncio.gather(*self._background, return_exceptions=True)
        leases = list(self._held)
        self._held.clear()
        if leases:
            with contextlib.suppress(Exception):
                await self._redis.zrem(self._key, *leases)
