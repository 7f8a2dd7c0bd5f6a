"""Per-key limits in Redis, shared by every gateway replica.

- Requests per minute: GCRA (the generic cell rate algorithm) on one key per API key,
  `hx:limit:rpm:{key}`, holding the theoretical arrival time; a full minute's budget may
  come as a burst. Redis's clock, so replicas agree.
- Concurrent runs: `hx:limit:runs:{key}`, a sorted set of the key's unfinished runs scored
  by when they must have ended (their deadline plus a margin). The caller prunes finished
  runs first; an entry left by a crashed caller expires by its score.
"""

import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from redis.asyncio import Redis

from hypereyes.redis_client import LUA_NOW_MS

RPM_KEY = "hx:limit:rpm:"
RUNS_KEY = "hx:limit:runs:"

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

# KEYS: runs key. ARGV: max, run id, its deadline ms from now. → {1, 0} | {0, retry ms}
_RUNS = (
    LUA_NOW_MS
    + """
redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', now)
if redis.call('ZCARD', KEYS[1]) >= tonumber(ARGV[1]) then
  local first = redis.call('ZRANGE', KEYS[1], 0, 0, 'WITHSCORES')
  return {0, math.max(1000, tonumber(first[2]) - now)}
end
local deadline = now + tonumber(ARGV[3])
redis.call('ZADD', KEYS[1], deadline, ARGV[2])
redis.call('PEXPIREAT', KEYS[1], deadline)
return {1, 0}
"""
)


@dataclass(frozen=True)
class Decision:
    allowed: bool
    retry_after_s: int = 0
    """Whole seconds, for the `Retry-After` header."""


def _decision(reply: list[int]) -> Decision:
    return Decision(bool(reply[0]), math.ceil(int(reply[1]) / 1000))


class Limits:
    def __init__(self, redis: "Redis", *, rpm: int, max_runs: int) -> None:
        self._redis = redis
        self._rpm = rpm
        self._max_runs = max_runs
        self._rate = redis.register_script(_RATE)
        self._runs = redis.register_script(_RUNS)

    async def request(self, key_id: str) -> Decision:
        """Count one request against the key's per-minute budget."""
        interval_ms = 60_000 / self._rpm
        return _decision(await self._rate(keys=[RPM_KEY + key_id], args=[interval_ms, self._rpm]))

    async def start_run(
        self,
        key_id: str,
        run_id: str,
        deadline_s: float,
        finished: Callable[[list[str]], Awaitable[set[str]]],
    ) -> Decision:
        """Take one of the key's run slots for `run_id` (until `deadline_s` at the most);
        `finished` says which of the key's runs have ended, to free their slots first."""
        key = RUNS_KEY + key_id
        stored: list[Any] = await self._redis.zrange(key, 0, -1)
        members = [m.decode() for m in stored]
        done = await finished(members) if members else set()
        if done:
            await self._redis.zrem(key, *done)
        margin_ms = 60_000  # queue wait and hand-overs come on top of the run's own deadline
        deadline_ms = int(deadline_s * 1000) + margin_ms
        return _decision(await self._runs(keys=[key], args=[self._max_runs, run_id, deadline_ms]))

    async def end_run(self, key_id: str, run_id: str) -> None:
        await self._redis.zrem(RUNS_KEY + key_id, run_id)
