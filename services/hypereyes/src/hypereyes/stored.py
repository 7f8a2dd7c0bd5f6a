"""What each API key keeps in Redis, in bytes: one ledger per key, shared by every
service that stores on a key's behalf (the gateway: a run's images and record; the
search adapter: an evaluation's recorded searches) and every replica.

`hx:limit:stored:{key}` is a sorted set of the key's stored items (`run_…`, `rec:…`),
scored by when the item's data expires (ms; `+inf`: kept until deleted);
`hx:limit:stored-bytes:{key}` holds each item's bytes and, under `_total`, their sum, so
a check costs O(1) however many items a key holds over a day. An item's bytes are freed
when its score passes (its data expired with it) or when it is deleted (`forget`). The
braces are a hash tag: one script reads and writes both, on one shard of a cluster.
"""

import math
from dataclasses import dataclass
from typing import Any

from hypereyes.redis_client import LUA_NOW_MS, RedisClient

ITEMS_KEY = "hx:limit:stored:{{{}}}"
BYTES_KEY = "hx:limit:stored-bytes:{{{}}}"
TOTAL = "_total"
WALKED_FOR_RETRY = 1000
"""Of a full key's items, how many (the soonest to expire) are read to say when enough
frees; past them, the answer is 'not by expiry alone'."""

_PRUNE = """
local function drop(item)
  local bytes = tonumber(redis.call('HGET', KEYS[2], item) or '0')
  redis.call('HDEL', KEYS[2], item)
  redis.call('HINCRBY', KEYS[2], '_total', -bytes)
  redis.call('ZREM', KEYS[1], item)
end
for _, gone in ipairs(redis.call('ZRANGEBYSCORE', KEYS[1], '-inf', now)) do drop(gone) end
local held = tonumber(redis.call('HGET', KEYS[2], '_total') or '0')
"""

_KEEP_ALIVE = """
local last = redis.call('ZRANGE', KEYS[1], -1, -1, 'WITHSCORES')
if #last == 0 then
  redis.call('DEL', KEYS[1], KEYS[2])
elseif last[2] == 'inf' then
  redis.call('PERSIST', KEYS[1])
  redis.call('PERSIST', KEYS[2])
else
  redis.call('PEXPIREAT', KEYS[1], math.ceil(tonumber(last[2])))
  redis.call('PEXPIREAT', KEYS[2], math.ceil(tonumber(last[2])))
end
"""

# KEYS: items, bytes. ARGV: item, bytes, ttl ms (0: until deleted), max bytes (0: no
# check, the bytes are counted whatever the total), items read for when it frees.
# → {1, held} | {0, held, frees in ms (-1: not by expiry alone)}
_TAKE = (
    LUA_NOW_MS
    + _PRUNE
    + """
local want, max = tonumber(ARGV[2]), tonumber(ARGV[4])
if max > 0 and held + want > max then
  local freed = 0
  local soonest = redis.call('ZRANGE', KEYS[1], 0, tonumber(ARGV[5]) - 1, 'WITHSCORES')
  for i = 1, #soonest, 2 do
    if soonest[i + 1] == 'inf' then break end
    freed = freed + tonumber(redis.call('HGET', KEYS[2], soonest[i]) or '0')
    if held - freed + want <= max then return {0, held, tonumber(soonest[i + 1]) - now} end
  end
  return {0, held, -1}
end
local ttl = tonumber(ARGV[3])
local score = '+inf'
if ttl > 0 then score = now + ttl end
redis.call('ZADD', KEYS[1], 'GT', score, ARGV[1])
redis.call('HINCRBY', KEYS[2], ARGV[1], want)
redis.call('HINCRBY', KEYS[2], '_total', want)
"""
    + _KEEP_ALIVE
    + """
return {1, held + want}
"""
)

# KEYS: items, bytes. ARGV: items. → bytes freed
_FORGET = (
    LUA_NOW_MS
    + _PRUNE
    + """
local freed = 0
for i = 1, #ARGV do
  freed = freed + tonumber(redis.call('HGET', KEYS[2], ARGV[i]) or '0')
  drop(ARGV[i])
end
"""
    + _KEEP_ALIVE
    + """
return freed
"""
)

# KEYS: items, bytes. → bytes held
_HELD = LUA_NOW_MS + _PRUNE + _KEEP_ALIVE + "return held\n"


@dataclass(frozen=True)
class Taken:
    allowed: bool
    held_bytes: int
    """What the key holds: with the new item's bytes when allowed, without when not."""
    frees_in_s: float | None = None
    """When refused: how soon enough of the key's data expires for the item to fit (None:
    not by expiry alone; something must be deleted)."""


class StoredBytes:
    def __init__(self, redis: RedisClient) -> None:
        self._redis = redis
        self._take = redis.register_script(_TAKE)
        self._forget = redis.register_script(_FORGET)
        self._held = redis.register_script(_HELD)

    async def take(
        self, key_id: str, item: str, nbytes: int, *, ttl_s: int | None, max_bytes: int = 0
    ) -> Taken:
        """Count `nbytes` more for `item` of the key, kept `ttl_s` (None: until deleted), if
        the key's total stays within `max_bytes` (0: counted whatever the total: what was
        stored already must be counted). An item taken again adds its bytes; its expiry
        only ever moves later."""
        ttl_ms = 0 if ttl_s is None else max(1, ttl_s * 1000)
        args: list[str | int] = [item, nbytes, ttl_ms, max_bytes, WALKED_FOR_RETRY]
        reply: list[Any] = await self._take(keys=_keys(key_id), args=args)
        if int(reply[0]):
            return Taken(True, int(reply[1]))
        frees_ms = int(reply[2])
        return Taken(False, int(reply[1]), None if frees_ms < 0 else math.ceil(frees_ms / 1000))

    async def forget(self, key_id: str, *items: str) -> int:
        """Free these items' bytes (their data was deleted); the bytes freed."""
        if not items:
            return 0
        return int(await self._forget(keys=_keys(key_id), args=list(items)))

    async def bytes_of(self, key_id: str, item: str) -> int:
        """What one item of the key holds (0 once expired or forgotten)."""
        value = await self._redis.hget(BYTES_KEY.format(key_id), item)
        return int(value or 0)

    async def held(self, key_id: str) -> int:
        """What the key holds now, in bytes."""
        return int(await self._held(keys=_keys(key_id), args=[]))


def _keys(key_id: str) -> list[str]:
    return [ITEMS_KEY.format(key_id), BYTES_KEY.format(key_id)]
