"""Following the events of any number of runs over one Redis connection.

A process that serves many waiting clients (a gateway replica: sync asks, SSE streams,
chat streams) must not give each its own blocking read. One reader task per process
`XREAD`s every followed run's stream in one blocking call and hands each entry to the
followers of that run, each through a bounded queue; a new follower wakes the reader
(an entry in a stream of the process's own) so its run joins the next call at once.

A follower first reads what its run's stream already holds past its id with one short
`XRANGE`, then takes the reader's entries, skipping any it has seen, so it gets every
event once, in order, wherever it started. One that reads too slowly for its queue is
dropped with `TooSlow`: the stream is the record, so it resumes from the last id it got.
"""

import asyncio
import logging
import uuid
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

from redis.exceptions import RedisError

from hypereyes_orchestrator.api import FINAL_STATUSES
from hypereyes_orchestrator.events import RunEvent
from hypereyes_orchestrator.store import RunNotFound, RunStore, decode_event, events_key

log = logging.getLogger(__name__)
BUFFER = 1000
"""Events a follower may have waiting before it is too slow (a run has a few dozen)."""
BLOCK_MS = 1000


class TooSlow(Exception):
    """The follower's buffer filled: it read more slowly than its run wrote."""


@dataclass(eq=False)  # by identity: a set holds them
class _Follower:
    queue: asyncio.Queue[RunEvent | None]
    """Bounded; None at the end of it: the follower was too slow."""
    slow: bool = False


@dataclass
class _Stream:
    cursor: str
    """The last entry the reader read of this stream."""
    followers: set[_Follower] = field(default_factory=set)


class EventHub:
    """The runs' events for every follower in this process, through one reader."""

    def __init__(self, store: RunStore, *, buffer: int = BUFFER) -> None:
        self._store = store
        self._buffer = buffer
        self._streams: dict[str, _Stream] = {}
        self._wake = f"hx:follow:{uuid.uuid4().hex}"
        self._wake_cursor = "0-0"
        self._woken = False
        """A wake-up is on its way: the followers that come meanwhile need no other."""
        self._reader: asyncio.Task[None] | None = None

    @property
    def followed(self) -> int:
        """Runs followed now."""
        return len(self._streams)

    async def follow(self, run_id: str, after: str) -> AsyncIterator[RunEvent]:
        """The run's events after the id `after`, until `run.finished`; at once nothing
        for a finished run whose end is at or before `after`. Raises RunNotFound, and
        TooSlow for a follower that fell a buffer behind."""
        follower = _Follower(asyncio.Queue(maxsize=self._buffer))
        key = events_key(run_id)
        stream = self._streams.setdefault(key, _Stream(cursor=after))
        stream.followers.add(follower)
        try:
            await self._wake_reader()
            # What the stream holds already, then the reader's.
            batch = await self._store.events(run_id, after)
            for event in batch.events:
                yield event
            while batch.more:
                batch = await self._store.events(run_id, batch.last)
                for event in batch.events:
                    yield event
            if batch.ended:
                return
            if batch.last == after:  # nothing past `after`: is more to come?
                status = await self._store.status(run_id)
                if status is None:
                    raise RunNotFound(run_id)
                if status in FINAL_STATUSES:
                    return  # its run.finished is behind `after`
            async for event in self._live(follower, batch.last):
                yield event
        finally:
            self._leave(key, follower)

    async def _live(self, follower: _Follower, last: str) -> AsyncIterator[RunEvent]:
        seen = _id(last)
        while True:
            event = await follower.queue.get()
            if event is None:
                raise TooSlow("the client read the run's events too slowly")
            if _id(event.id) <= seen:
                continue  # read already from the stream itself
            yield event
            if event.type == "run.finished":
                return

    def _leave(self, key: str, follower: _Follower) -> None:
        stream = self._streams.get(key)
        if stream is None:
            return
        stream.followers.discard(follower)
        if not stream.followers:
            del self._streams[key]

    async def _wake_reader(self) -> None:
        if self._reader is None or self._reader.done():
            self._reader = asyncio.create_task(self._read())
            return
        if self._woken:
            return
        # The reader is blocked on the streams it knew: an entry in its own wakes it.
        self._woken = True
        async with self._store.redis.pipeline(transaction=False) as pipe:
            pipe.xadd(self._wake, {"w": "1"}, maxlen=1, approximate=False)
            pipe.expire(self._wake, 60)
            await pipe.execute()

    async def _read(self) -> None:
        """Until no run is followed: read every followed stream, hand out the entries."""
        while self._streams:
            self._woken = False  # this read sees every stream followed so far
            streams: dict[Any, Any] = {self._wake: self._wake_cursor}
            streams.update((key, s.cursor) for key, s in self._streams.items())
            try:
                reply: Any = await self._store.redis.xread(streams, count=100, block=BLOCK_MS)
            except RedisError as exc:
                log.warning("following runs' events failed (%s); retrying", type(exc).__name__)
                await asyncio.sleep(0.5)
                continue
            for raw_key, entries in reply or []:
                key = raw_key.decode()
                if key == self._wake:
                    self._wake_cursor = entries[-1][0].decode()
                    continue
                self._hand_out(key, entries)

    def _hand_out(self, key: str, entries: list[tuple[bytes, dict[bytes, bytes]]]) -> None:
        stream = self._streams.get(key)
        if stream is None:
            return
        for entry, fields in entries:
            stream.cursor = entry.decode()
            event = decode_event(stream.cursor, fields)
            if event is None:
                continue
            for follower in list(stream.followers):
                _offer(follower, event)
        if any(fields.get(b"type") == b"run.finished" for _, fields in entries):
            del self._streams[key]  # nothing follows; its followers end on that event


def _offer(follower: _Follower, event: RunEvent) -> None:
    if follower.slow:
        return
    try:
        follower.queue.put_nowait(event)
    except asyncio.QueueFull:
        # Dropped whole, not with a gap: it resumes from the last event it took.
        follower.slow = True
        while not follower.queue.empty():
            follower.queue.get_nowait()
        follower.queue.put_nowait(None)


def _id(entry: str) -> tuple[int, int]:
    ms, _, seq = entry.partition("-")
    return int(ms), int(seq or 0)
