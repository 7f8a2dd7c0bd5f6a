"""A key's recent runs, for `GET /v1/runs`, shared by every gateway replica.

`hx:recent:{key}` is a sorted set of the key's run ids scored by when they were asked
(Redis's clock), the newest `KEEP` kept; `hx:recent:{key}:asked` holds each one's question
as the client asked it (a follow-up's run asks it with the session's earlier exchanges).
Both expire with the runs they name. The braces are a hash tag: one script writes both,
so on a Redis Cluster they share a shard.
"""

from dataclasses import dataclass
from typing import Any

from hypereyes.redis_client import LUA_NOW_MS, RedisClient

KEEP = 100
"""Runs remembered per key; older ones are still readable by id until they expire."""
QUESTION_CHARS = 300
"""Of a question, what the list keeps."""
RUNS_KEY = "hx:recent:{{{}}}"
ASKED_KEY = "hx:recent:{{{}}}:asked"

# KEYS: runs, asked. ARGV: run id, question, keep, ttl ms.
_ADD = (
    LUA_NOW_MS
    + """
redis.call('ZADD', KEYS[1], now, ARGV[1])
redis.call('HSET', KEYS[2], ARGV[1], ARGV[2])
local over = redis.call('ZCARD', KEYS[1]) - tonumber(ARGV[3])
if over > 0 then
  for _, gone in ipairs(redis.call('ZPOPMIN', KEYS[1], over)) do
    redis.call('HDEL', KEYS[2], gone)
  end
end
redis.call('PEXPIRE', KEYS[1], ARGV[4])
redis.call('PEXPIRE', KEYS[2], ARGV[4])
"""
)


@dataclass(frozen=True)
class Recent:
    run_id: str
    question: str


class RecentRuns:
    def __init__(self, redis: RedisClient, *, ttl_s: int) -> None:
        """`ttl_s`: how long the run store keeps a run (`ORCH_RUN_TTL_S`)."""
        self._redis = redis
        self._ttl_ms = ttl_s * 1000
        self._add = redis.register_script(_ADD)

    async def add(self, key_id: str, run_id: str, question: str) -> None:
        keys = [RUNS_KEY.format(key_id), ASKED_KEY.format(key_id)]
        await self._add(keys=keys, args=[run_id, question[:QUESTION_CHARS], KEEP, self._ttl_ms])

    async def newest(self, key_id: str, limit: int) -> list[Recent]:
        """The key's `limit` newest runs, newest first (some may have expired since)."""
        ids: list[Any] = await self._redis.zrevrange(RUNS_KEY.format(key_id), 0, limit - 1)
        if not ids:
            return []
        questions: list[Any] = await self._redis.hmget(ASKED_KEY.format(key_id), ids)
        return [
            Recent(run_id.decode(), question.decode() if question else "")
            for run_id, question in zip(ids, questions, strict=True)
        ]

    async def question(self, key_id: str, run_id: str) -> str | None:
        asked: Any = await self._redis.hget(ASKED_KEY.format(key_id), run_id)
        return asked.decode() if asked is not None else None
