"""A key's recent runs, for `GET /v1/runs`, shared by every gateway replica.

`hx:recent:{key}` is a sorted set of the key's run ids scored by when they were asked
(Redis's clock), the newest `KEEP` kept, expiring with the runs it names.
"""

from typing import Any

from hypereyes.redis_client import LUA_NOW_MS, RedisClient

KEEP = 100
"""Runs remembered per key; older ones are still readable by id until they expire."""
RUNS_KEY = "hx:recent:{{{}}}"

# KEYS: runs. ARGV: run id, keep, ttl ms.
_ADD = (
    LUA_NOW_MS
    + """
redis.call('ZADD', KEYS[1], now, ARGV[1])
local over = redis.call('ZCARD', KEYS[1]) - tonumber(ARGV[2])
if over > 0 then redis.call('ZPOPMIN', KEYS[1], over) end
redis.call('PEXPIRE', KEYS[1], ARGV[3])
"""
)


class RecentRuns:
    def __init__(self, redis: RedisClient, *, ttl_s: int) -> None:
        """`ttl_s`: how long the run store keeps a run (`ORCH_RUN_TTL_S`)."""
        self._redis = redis
        self._ttl_ms = ttl_s * 1000
        self._add = redis.register_script(_ADD)

    async def add(self, key_id: str, run_id: str) -> None:
        await self._add(keys=[RUNS_KEY.format(key_id)], args=[run_id, KEEP, self._ttl_ms])

    async def newest(self, key_id: str, limit: int) -> list[str]:
        """The key's `limit` newest run ids, newest first (some may have expired since)."""
        ids: list[Any] = await self._redis.zrevrange(RUNS_KEY.format(key_id), 0, limit - 1)
        return [run_id.decode() for run_id in ids]
