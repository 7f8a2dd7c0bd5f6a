"""Per-key limits in Redis, shared by every gateway replica.

- Requests per minute: GCRA (the generic cell rate algorithm) on one key per API key,
  `hx:limit:rpm:{key}`, holding the theoretical arrival time; a full minute's budget may
  come as a burst. Redis's clock, so replicas agree.
- Image reads per minute (`/v1/runs/{id}/images/…`): the same, on `hx:limit:images:{key}`,
  a budget of their own (a run viewer loads a run's images at once: a minute's worth).
- Concurrent runs: `hx:limit:runs:{key}`, a sorted set of the key's unfinished runs. A
  run holds its slot until it ends — finished, failed, cancelled, or expired from the
  store — however long it waits in the queue. The scores are when a run's record expires
  (the run store's TTL), so an entry is dropped with the run it names, never before. The
  caller says which of the key's runs ended and which have no record; a run with no record
  keeps its slot while its submit may still be storing it (`SUBMIT_GRACE_MS` after the slot
  was taken), so parallel submits can't free each other's slots. `hx:limit:pixels:{key}`
  holds each of those runs' decoded pixels: a key's runs in flight hold at most
  `max_pixels` together.
- Bytes stored: `hypereyes.stored`, the ledger of what each key keeps in Redis.

The braces of the last two are literal, a hash tag: one script updates both, so on a
Redis Cluster they share a shard.
"""

import math
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Any

from hypereyes.redis_client import LUA_NOW_MS, RedisClient
from hypereyes.stored import StoredBytes, Taken
from hypereyes_orchestrator.client import Ended

RPM_KEY = "hx:limit:rpm:"
IMAGE_READS_KEY = "hx:limit:images:"
RUNS_KEY = "hx:limit:runs:{{{}}}"
PIXELS_KEY = "hx:limit:pixels:{{{}}}"

# KEYS: rpm key. ARGV: interval ms, burst. → {1, 0} allowed | {0, retry-after ms}
_RATE = (
    LUA_NOW_MS
    + """
local interval, burst = tonumber(ARGV[1]), tonumber(ARGV[2])
local tat = math.max(tonumber(redis.call('GET', KEYS[1]) or 0), now)
local new_tat = tat + interval
local allowed_at = new_tat - burst * interval
if allowed_at > now then return {0, allowed_at - now} end
redis.call('SET', KEYS[1], new_tat, 'PX', math.max(1, math.ceil(new_tat - now)))
return {1, 0}
"""
)

# KEYS: runs, pixels. ARGV: max runs, run id, the run record's TTL ms, retry ms, the run's
# pixels, max pixels, submit grace ms, n ended, the n ended runs, then the runs with no
# record. → {1, 0} | {0, retry, 'runs' | 'pixels'}
_RUNS = (
    LUA_NOW_MS
    + """
local function forget(run) redis.call('ZREM', KEYS[1], run); redis.call('HDEL', KEYS[2], run) end
for _, gone in ipairs(redis.call('ZRANGEBYSCORE', KEYS[1], '-inf', now)) do
  redis.call('HDEL', KEYS[2], gone)
end
redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', now)
local ttl, grace, ended = tonumber(ARGV[3]), tonumber(ARGV[7]), tonumber(ARGV[8])
for i = 9, 8 + ended do forget(ARGV[i]) end
for i = 9 + ended, #ARGV do
  local expires = redis.call('ZSCORE', KEYS[1], ARGV[i])
  if expires and tonumber(expires) - ttl + grace <= now then forget(ARGV[i]) end
end
if redis.call('ZCARD', KEYS[1]) >= tonumber(ARGV[1]) then
  return {0, tonumber(ARGV[4]), 'runs'}
end
local held = 0
for _, pixels in ipairs(redis.call('HVALS', KEYS[2])) do held = held + tonumber(pixels) end
if held > 0 and held + tonumber(ARGV[5]) > tonumber(ARGV[6]) then
  return {0, tonumber(ARGV[4]), 'pixels'}
end
local expires = now + ttl
redis.call('ZADD', KEYS[1], expires, ARGV[2])
redis.call('HSET', KEYS[2], ARGV[2], ARGV[5])
redis.call('PEXPIREAT', KEYS[1], expires)
redis.call('PEXPIREAT', KEYS[2], expires)
return {1, 0}
"""
)
SUBMIT_GRACE_MS = 60_000
"""How long a run with no record keeps its slot: its submit (images stored, then the
record) takes well under this; a submit interrupted for good frees it then."""
RETRY_MS = 5000
"""When all of a key's slots are taken, when to try again: runs end at their own pace."""


@dataclass(frozen=True)
class Decision:
    allowed: bool
    retry_after_s: int = 0
    """Whole seconds, for the `Retry-After` header."""
    limit: str | None = None
    """Which of a key's run limits refused: `runs` (at once) or `pixels` (in flight)."""


def _decision(reply: list[Any]) -> Decision:
    limit = reply[2].decode() if len(reply) > 2 else None
    return Decision(bool(reply[0]), math.ceil(int(reply[1]) / 1000), limit)


class Limits:
    def __init__(
        self,
        redis: RedisClient,
        *,
        rpm: int,
        max_runs: int,
        max_pixels: int,
        run_ttl_s: int,
        max_stored_bytes: int = 0,
        image_reads_per_min: int = 120,
    ) -> None:
        """`max_pixels`: what a key's runs in flight may decode together; `run_ttl_s`: how
        long the run store keeps a run (`ORCH_RUN_TTL_S`); `max_stored_bytes`: what a key
        may keep in the store (0: no bound); `image_reads_per_min`: a key's reads of its
        runs' images."""
        self._image_reads = image_reads_per_min
        self._redis = redis
        self._stored = StoredBytes(redis)
        self._max_stored = max_stored_bytes
        self._rpm = rpm
        self._max_runs = max_runs
        self._max_pixels = max_pixels
        self._run_ttl_ms = run_ttl_s * 1000
        self._rate = redis.register_script(_RATE)
        self._runs = redis.register_script(_RUNS)

    async def request(self, key_id: str) -> Decision:
        """Count one request against the key's per-minute budget."""
        interval_ms = 60_000 / self._rpm
        return _decision(await self._rate(keys=[RPM_KEY + key_id], args=[interval_ms, self._rpm]))

    async def image_read(self, key_id: str) -> Decision:
        """Count one read of a run's image against the key's per-minute budget of them."""
        interval_ms = 60_000 / self._image_reads
        keys = [IMAGE_READS_KEY + key_id]
        return _decision(await self._rate(keys=keys, args=[interval_ms, self._image_reads]))

    async def start_run(
        self,
        key_id: str,
        run_id: str,
        pixels: int,
        ended: Callable[[Sequence[str]], Awaitable[Ended]],
    ) -> Decision:
        """Take one of the key's run slots for `run_id` (whose images decode to `pixels`),
        until it ends; `ended` says which of the key's runs ended and which have no record,
        to free their slots first (in the same script that takes the new one). A key's
        first run is never refused its pixels: the gateway bounds one run's already."""
        key = RUNS_KEY.format(key_id)
        stored: list[Any] = await self._redis.zrange(key, 0, -1)
        members = [m.decode() for m in stored]
        gone = await ended(members) if members else Ended(frozenset(), frozenset())
        args: list[str | int] = [
            self._max_runs,
            run_id,
            self._run_ttl_ms,
            RETRY_MS,
            pixels,
            self._max_pixels,
            SUBMIT_GRACE_MS,
            len(gone.finished),
            *gone.finished,
            *gone.missing,
        ]
        return _decision(await self._runs(keys=[key, PIXELS_KEY.format(key_id)], args=args))

    async def store_run(self, key_id: str, run_id: str, nbytes: int, *, ttl_s: int) -> Taken:
        """Count what the run makes the store keep (`nbytes`, for `ttl_s`) against the
        key's bytes stored; not taken when over (nothing is counted then)."""
        return await self._stored.take(
            key_id, run_id, nbytes, ttl_s=ttl_s, max_bytes=self._max_stored
        )

    async def unstore_run(self, key_id: str, run_id: str) -> None:
        """A run that was not queued after all: its bytes were never stored."""
        await self._stored.forget(key_id, run_id)

    @property
    def max_stored_bytes(self) -> int:
        return self._max_stored

    async def end_run(self, key_id: str, run_id: str) -> None:
        await self._forget(key_id, run_id)

    async def _forget(self, key_id: str, *run_ids: str) -> None:
        """Free the slots (and the pixels) of these runs of the key, in one round trip."""
        async with self._redis.pipeline(transaction=True) as pipe:
            pipe.zrem(RUNS_KEY.format(key_id), *run_ids)
            pipe.hdel(PIXELS_KEY.format(key_id), *run_ids)
            await pipe.execute()
