"""The result cache: versioned, content-addressed Redis keys; TTL per kind; three modes.

Key: `hx:search:v1:{backend}:{kind}:{digest}`, the digest a sha256 over the normalized
query (or the image's sha256), `top_k` and the backend's result-affecting options. The
SerpAPI key is never part of it. Values are JSON `{"stored_at": unix_s, "items": [...]}`.

A key being fetched has a single-flight lock beside it, `hx:search:v1:lock:{key}` (the
braces literal, a hash tag: on a Redis Cluster the lock shares its key's shard, so one
script reads the one and takes the other), held by a random token; storing the result and
releasing the lock is one round trip.

Modes: `normal` stores with the kind's TTL; `record` stores with no TTL, keeping every
result for a reproducible evaluation set; `replay` never stores and never goes upstream.
The adapter has one mode (`SEARCH_CACHE_MODE`); a request may ask for `record` or
`replay` in a namespace of its own (`CacheControl`, an evaluation's), whose keys are
`hx:search:v1:ns:{namespace}:{backend}:{kind}:{digest}`. An adapter in `replay` replays
every request.
"""

import hashlib
import json
import logging
import time
import unicodedata
import uuid
from typing import Any, Literal

from pydantic import BaseModel, ValidationError

from hypereyes.redis_client import RedisClient
from hypereyes_search.api import CacheControl, SearchItem

log = logging.getLogger(__name__)

KEY_VERSION = "v1"
_PREFIX = f"hx:search:{KEY_VERSION}:"

_UNLOCK = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
"""
# The cached value, or else the lock: {1, value} | {2} (locked, ours) | {0} (someone's).
_GET_OR_LOCK = """
local value = redis.call('GET', KEYS[1])
if value then return {1, value} end
if redis.call('SET', KEYS[2], ARGV[1], 'NX', 'PX', ARGV[2]) then return {2} end
return {0}
"""
_RENEW_LOCK = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('PEXPIRE', KEYS[1], ARGV[2]) end
return 0
"""
_STORE_AND_UNLOCK = """
if ARGV[3] == 'keep' then
  redis.call('SET', KEYS[1], ARGV[1])
else
  redis.call('SET', KEYS[1], ARGV[1], 'EX', ARGV[3])
end
if redis.call('GET', KEYS[2]) == ARGV[2] then return redis.call('DEL', KEYS[2]) end
return 0
"""
Kind = Literal["text", "image"]
CacheMode = Literal["normal", "record", "replay"]


def normalize_query(text: str) -> str:
    """NFKC, white space collapsed and trimmed. Case is kept: backends may weigh it."""
    return " ".join(unicodedata.normalize("NFKC", text).split())


class CachedResult(BaseModel):
    stored_at: float
    items: list[SearchItem]


def _parse(key: str, value: bytes | str) -> CachedResult | None:
    """A stored result; None (a miss) for a value this version can't read."""
    try:
        return CachedResult.model_validate_json(value)
    except ValidationError:
        log.warning("unreadable cached value at %s: treated as a miss", key)
        return None


class SearchCache:
    def __init__(
        self,
        redis: RedisClient,
        *,
        backend: str,
        backend_options: dict[str, Any],
        mode: CacheMode,
        ttl_s: dict[Kind, int],
    ) -> None:
        self._redis = redis
        self._backend = backend
        self._options = backend_options
        self.mode: CacheMode = mode
        self._ttl_s = ttl_s
        self._unlock = redis.register_script(_UNLOCK)
        self._get_or_lock = redis.register_script(_GET_OR_LOCK)
        self._store_and_unlock = redis.register_script(_STORE_AND_UNLOCK)
        self._renew_lock = redis.register_script(_RENEW_LOCK)

    def mode_for(self, control: CacheControl | None) -> CacheMode:
        """The mode a request gets: its own, unless the adapter only replays."""
        if control is None or self.mode == "replay":
            return self.mode
        return control.mode

    def key(self, kind: Kind, query: str, top_k: int, namespace: str | None = None) -> str:
        """`query` is the normalized text, or the image's sha256."""
        material = json.dumps(
            {"q": query, "top_k": top_k, "options": self._options},
            sort_keys=True,
            ensure_ascii=False,
        )
        digest = hashlib.sha256(material.encode()).hexdigest()
        space = "" if namespace is None else f"ns:{namespace}:"
        return f"{_PREFIX}{space}{self._backend}:{kind}:{digest}"

    @staticmethod
    def lock_key(key: str) -> str:
        """The single-flight lock of a cache key: `hx:search:v1:lock:{key}`."""
        return f"{_PREFIX}lock:{{{key}}}"

    async def get_many(self, keys: list[str]) -> list[CachedResult | None]:
        """One round trip (a pipeline, not MGET: the keys are on any shard of a cluster)."""
        if not keys:
            return []
        async with self._redis.pipeline(transaction=False) as pipe:
            for key in keys:
                pipe.get(key)
            values = await pipe.execute()
        return [None if v is None else _parse(key, v) for key, v in zip(keys, values, strict=True)]

    async def get(self, key: str) -> CachedResult | None:
        return (await self.get_many([key]))[0]

    async def get_or_lock(self, key: str, ttl_ms: int) -> CachedResult | str | None:
        """The cached result; else the single-flight lock of `key` (its token); else None:
        someone else holds the lock. One round trip, so no result slips in between."""
        token = uuid.uuid4().hex
        answer = await self._get_or_lock(keys=[key, self.lock_key(key)], args=[token, ttl_ms])
        if answer[0] == 1:
            cached = _parse(key, answer[1])
            if cached is not None:
                return cached
            await self._redis.delete(key)  # unreadable: gone, so the next try can lock it
            answer = await self._get_or_lock(keys=[key, self.lock_key(key)], args=[token, ttl_ms])
            if answer[0] == 1:  # rewritten meanwhile: readable or not, someone else's result
                return _parse(key, answer[1])
        return token if answer[0] == 2 else None

    async def locked(self, key: str) -> bool:
        return bool(await self._redis.exists(self.lock_key(key)))

    async def renew_lock(self, key: str, token: str, ttl_ms: int) -> bool:
        """Extend our single-flight lock of `key`; False when it is no longer ours."""
        return bool(await self._renew_lock(keys=[self.lock_key(key)], args=[token, ttl_ms]))

    async def unlock(self, key: str, token: str) -> None:
        await self._unlock(keys=[self.lock_key(key)], args=[token])

    async def put_and_unlock(
        self, key: str, kind: Kind, items: list[SearchItem], token: str, *, keep: bool
    ) -> None:
        """Store `items` (for good when `keep`, as `record` does; else with the kind's TTL)
        and release the lock, in one round trip.

        The result lands before the lock goes, so whoever waits on the lock finds it.
        """
        value = CachedResult(stored_at=time.time(), items=items).model_dump_json()
        ttl = "keep" if keep else str(self._ttl_s[kind])
        await self._store_and_unlock(keys=[key, self.lock_key(key)], args=[value, token, ttl])
