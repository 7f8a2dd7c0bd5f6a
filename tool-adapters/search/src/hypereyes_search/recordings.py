"""An API key's recorded searches: the namespaces it recorded, what each holds, deleting one.

A namespace belongs to the key that recorded it (`CacheControl.owner`, which the gateway
sets from the caller's key, never the client): its results live under
`hx:search:v1:ns:{owner}/{namespace}:…`, so another key's replay of the same name reads
its own namespace, not this one. Each recorded result's key is listed in
`hx:search:v1:recorded:{owner}:{namespace}` (to delete them), the key's namespaces in
`hx:search:v1:recorded:{owner}`, and their bytes are counted in the owner's ledger of bytes
stored (`hypereyes.stored`, item `rec:{namespace}`) until the namespace is forgotten.
"""

from dataclasses import dataclass
from typing import Any

from hypereyes.redis_client import RedisClient
from hypereyes.stored import StoredBytes

_PREFIX = "hx:search:v1:recorded:"
DELETED_AT_ONCE = 500


@dataclass(frozen=True)
class Recording:
    namespace: str
    searches: int
    """Results recorded."""
    bytes: int


def space(owner: str | None, namespace: str) -> str:
    """A namespace's part of its results' cache keys."""
    return namespace if owner is None else f"{owner}/{namespace}"


def _item(namespace: str) -> str:
    return f"rec:{namespace}"


class Recordings:
    def __init__(self, redis: RedisClient) -> None:
        self._redis = redis
        self._stored = StoredBytes(redis)

    async def add(self, owner: str, namespace: str, key: str, nbytes: int) -> None:
        """A result recorded under `key`: listed, and its bytes counted against `owner`."""
        async with self._redis.pipeline(transaction=False) as pipe:
            pipe.sadd(f"{_PREFIX}{owner}:{namespace}", key)
            pipe.sadd(f"{_PREFIX}{owner}", namespace)
            await pipe.execute()
        await self._stored.take(owner, _item(namespace), nbytes, ttl_s=None)

    async def list(self, owner: str) -> list[Recording]:
        members: Any = await self._redis.smembers(f"{_PREFIX}{owner}")
        names = sorted(name.decode() for name in members)
        return [await self._recording(owner, name) for name in names]

    async def forget(self, owner: str, namespace: str) -> Recording | None:
        """Delete the namespace's recorded results; what it held (None: no such recording)."""
        index = f"{_PREFIX}{owner}:{namespace}"
        if not await self._redis.sismember(f"{_PREFIX}{owner}", namespace):
            return None
        held = await self._recording(owner, namespace)
        while True:
            keys: Any = await self._redis.spop(index, DELETED_AT_ONCE)
            if not keys:
                break
            async with self._redis.pipeline(transaction=False) as pipe:
                for key in keys:  # one a command: on a cluster they are on any shard
                    pipe.delete(key)
                await pipe.execute()
        await self._redis.srem(f"{_PREFIX}{owner}", namespace)
        await self._stored.forget(owner, _item(namespace))
        return held

    async def _recording(self, owner: str, namespace: str) -> Recording:
        searches = int(await self._redis.scard(f"{_PREFIX}{owner}:{namespace}"))
        nbytes = await self._stored.bytes_of(owner, _item(namespace))
        return Recording(namespace, searches, nbytes)
