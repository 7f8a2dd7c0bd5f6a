"""Identical concurrent misses make one upstream call, within a replica and across replicas.

In a replica, callers of one key share one task. Across replicas, the first takes a
Redis lock (`hx:search:v1:lock:…`, expiring) and calls upstream; the others poll the
cache until the result lands there, or until the lock is gone without a result (the call
failed, and errors aren't cached), when one of them takes the lock and tries itself.
"""

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable

from hypereyes_search.api import SearchItem
from hypereyes_search.backends.base import BackendError
from hypereyes_search.cache import CachedResult, Kind, SearchCache

Fetch = Callable[[], Awaitable[list[SearchItem]]]

log = logging.getLogger(__name__)
_POLL_FIRST_S = 0.01
_POLL_MAX_S = 0.2


class SingleFlight:
    def __init__(self, cache: SearchCache, *, lock_ttl_s: float) -> None:
        self._cache = cache
        self._lock_ttl_ms = int(lock_ttl_s * 1000)
        self._flights: dict[str, asyncio.Task[tuple[list[SearchItem], bool]]] = {}

    async def run(
        self, key: str, kind: Kind, fetch: Fetch, *, keep: bool = False
    ) -> tuple[list[SearchItem], bool]:
        """The items for `key`, and whether another caller's upstream call produced them;
        `keep` stores them with no TTL."""
        task = self._flights.get(key)
        if task is not None:
            items, _ = await asyncio.shield(task)
            return items, True
        task = asyncio.create_task(self._lead(key, kind, fetch, keep))
        self._flights[key] = task
        task.add_done_callback(lambda _: self._flights.pop(key, None))
        return await asyncio.shield(task)

    async def _lead(
        self, key: str, kind: Kind, fetch: Fetch, keep: bool
    ) -> tuple[list[SearchItem], bool]:
        deadline = time.monotonic() + self._lock_ttl_ms / 1000
        while True:
            got = await self._cache.get_or_lock(key, self._lock_ttl_ms)
            if isinstance(got, CachedResult):  # another replica finished just before
                return got.items, True
            if got is None:
                cached = await self._await_other(key, deadline)
                if cached is not None:
                    return cached, True
                await asyncio.sleep(_POLL_FIRST_S)  # the lock went empty-handed: retry, gently
                continue
            try:
                items = await fetch()
            except BaseException:
                await self._unlock_quietly(key, got)
                raise
            try:
                await self._cache.put_and_unlock(key, kind, items, got, keep=keep)
            except Exception:  # the result stands; only its caching failed
                log.warning("could not cache a %s result", kind, exc_info=True)
                await self._unlock_quietly(key, got)
            return items, False

    async def _unlock_quietly(self, key: str, token: str) -> None:
        """Best effort: a lock left behind expires by itself."""
        try:
            await self._cache.unlock(key, token)
        except Exception:
            log.warning("could not release a single-flight lock", exc_info=True)

    async def _await_other(self, key: str, deadline: float) -> list[SearchItem] | None:
        """Poll until another replica's result is cached (items) or its lock is gone (None)."""
        pause = _POLL_FIRST_S
        while time.monotonic() < deadline:
            cached = await self._cache.get(key)
            if cached is not None:
                return cached.items
            if not await self._cache.locked(key):
                return None
            await asyncio.sleep(pause)
            pause = min(pause * 2, _POLL_MAX_S)
        raise BackendError("overloaded", "an identical search on another replica did not finish")
