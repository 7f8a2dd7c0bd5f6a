"""Identical concurrent misses make one upstream call, within a replica and across replicas.

In a replica, callers of one key share one task. Across replicas, the first takes a
Redis lock (`hx:search:v1:lock:…`) and calls upstream; the others poll the cache until the
result lands there, or until the lock is gone without a result (the call failed, and
errors aren't cached), when one of them takes the lock and tries itself. The lock is a
lease of `LEASE_S`, renewed while its call runs: a replica that dies mid-call holds the
others up for a lease at most, not for the longest a call may take.
"""

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable

from redis.exceptions import RedisError

from hypereyes_search.api import SearchItem
from hypereyes_search.backends.base import BackendError
from hypereyes_search.cache import CachedResult, Kind, SearchCache

Fetch = Callable[[], Awaitable[list[SearchItem]]]

log = logging.getLogger(__name__)
_POLL_FIRST_S = 0.01
_POLL_MAX_S = 0.2
LEASE_S = 5.0


class SingleFlight:
    def __init__(self, cache: SearchCache, *, wait_s: float, lease_s: float = LEASE_S) -> None:
        """`wait_s`: the longest an identical miss waits on another replica's call."""
        self._cache = cache
        self._wait_s = wait_s
        self._lease_ms = int(lease_s * 1000)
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
        deadline = time.monotonic() + self._wait_s
        while True:
            got = await self._cache.get_or_lock(key, self._lease_ms)
            if isinstance(got, CachedResult):  # another replica finished just before
                return got.items, True
            if got is None:
                cached = await self._await_other(key, deadline)
                if cached is not None:
                    return cached, True
                await asyncio.sleep(_POLL_FIRST_S)  # the lock went empty-handed: retry, gently
                continue
            try:
                items = await self._holding(key, got, fetch)
            except BaseException:
                await self._unlock_quietly(key, got)
                raise
            try:
                await self._cache.put_and_unlock(key, kind, items, got, keep=keep)
            except Exception:  # the result stands; only its caching failed
                log.warning("could not cache a %s result", kind, exc_info=True)
                await self._unlock_quietly(key, got)
            return items, False

    async def _holding(self, key: str, token: str, fetch: Fetch) -> list[SearchItem]:
        """`fetch()`, the lock renewed every third of its lease meanwhile."""
        done = asyncio.Event()
        renewer = asyncio.create_task(self._renew(key, token, done))
        try:
            return await fetch()
        finally:
            done.set()
            renewer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await renewer

    async def _renew(self, key: str, token: str, done: asyncio.Event) -> None:
        # `done` as well as the cancel: a cancel swallowed inside a Redis call (an inner
        # `wait_for` on Python 3.11 can) would otherwise keep it, and its leader, forever.
        while not done.is_set():
            await asyncio.sleep(self._lease_ms / 3000)
            if done.is_set():
                return
            try:
                if not await self._cache.renew_lock(key, token, self._lease_ms):
                    return  # lapsed (a stall, Redis lost it): another may lead now
            except RedisError:  # tried again at the next third; it may lapse meanwhile
                log.warning("could not renew a single-flight lock", exc_info=True)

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
