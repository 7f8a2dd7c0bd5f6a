"""Following the events of any number of runs over one Redis connection.

A process that serves many waiting clients (a gateway replica: sync asks, SSE streams,
chat streams) must not give each its own blocking read. The script that appends a run's
event to its stream (the record) also publishes it on the run's channel
(`live_channel`). One reader per process holds one pub/sub connection, subscribes the
channel of each run followed there, once however many follow it, and hands each message
to that run's followers through bounded queues. What it costs grows with the events
delivered, not with the runs followed (an `XREAD` of every followed stream costs
O(runs) per call: docs/orchestrator.md#following-runs has both measured).

A follower first waits until its run's channel is subscribed, then reads what the stream
holds past its id (`XRANGE`), then takes the channel's events, skipping any it has seen:
every event once, in order, wherever it started. Pub/sub loses messages only while its
connection is down, so after a reconnect every follower catches up from the stream again.
A follower whose id is past the end of its run's stream (an id the run has not written:
`Last-Event-ID` of another run, or made up) gets what the run writes past that id, and
when the run ends its following ends too, with nothing more if the run's `run.finished` is
at or before that id: as it would have, had it resumed from that id once the run ended.
One that reads too slowly for its queue is dropped with `TooSlow`: the stream is the
record, so it resumes from the last id it got.
"""

import asyncio
import contextlib
import enum
import logging
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from prometheus_client import Counter, Gauge
from redis.asyncio import Redis
from redis.asyncio.client import PubSub
from redis.exceptions import ConnectionError, RedisError

from hypereyes.redis_client import pubsub_node
from hypereyes_api.events import RunEvent
from hypereyes_api.runs import FINAL_STATUSES
from hypereyes_orchestrator.store import RunNotFound, RunStore, decode_live, live_channel

log = logging.getLogger(__name__)
BUFFER = 1000
"""Events a follower may have waiting before it is too slow (a run has a few dozen)."""
TEND_S = 0.1
"""How long after a run's last follower left its channel is unsubscribed."""


# In the process that follows (a gateway replica): its /metrics.
FOLLOWED = Gauge(
    "hypereyes_follow_runs",
    "Runs this process follows (their channels subscribed); a gateway's processes summed.",
    multiprocess_mode="livesum",
)
CUT_OFF = Counter(
    "hypereyes_follow_cut_off_total", "Followers cut off for reading too slowly for their buffer."
)
RESYNCS = Counter(
    "hypereyes_follow_resyncs_total",
    "Pub/sub reconnections, after each of which every follower caught up from the streams.",
)


class TooSlow(Exception):
    """The follower's buffer filled: it read more slowly than its run wrote."""


class _Signal(enum.Enum):
    SLOW = "the follower fell a buffer behind"
    RESYNC = "messages may have been lost: catch up from the stream"


@dataclass(eq=False)  # by identity: a set holds them
class _Follower:
    queue: asyncio.Queue[RunEvent | _Signal]
    slow: bool = False


@dataclass(eq=False)
class _Channel:
    followers: set[_Follower] = field(default_factory=set)
    subscribed: asyncio.Event = field(default_factory=asyncio.Event)
    """Redis has taken the SUBSCRIBE: nothing published from then on is missed."""
    subscribing: asyncio.Task[None] | None = None


class EventHub:
    """The runs' events for every follower in this process, through one reader."""

    def __init__(self, store: RunStore, *, buffer: int = BUFFER) -> None:
        self._store = store
        self._buffer = buffer
        self._channels: dict[bytes, _Channel] = {}
        self._idle: set[bytes] = set()
        """Channels whose last follower left: the reader unsubscribes them."""
        self._pubsub: PubSub | None = None
        self._node: Redis | None = None
        """Whom the pub/sub connection is to: the store's Redis, or one of its cluster's
        nodes (`pubsub_node`)."""
        self._reader: asyncio.Task[None] | None = None
        self._lock = asyncio.Lock()
        """Held while (un)subscribing: what goes on the wire is in the order of the dict."""
        self._pings = 0
        self._barriers: deque[tuple[int, Callable[[], None]]] = deque()
        """PINGs sent after SUBSCRIBEs, and what to do once Redis answers each: by then it
        has run every command sent before it (one connection's commands run in order)."""
        self._tender: asyncio.Task[None] | None = None
        self._resubscribed: asyncio.Task[None] | None = None

    @property
    def followed(self) -> int:
        """Runs followed now."""
        return sum(1 for channel in self._channels.values() if channel.followers)

    async def __aenter__(self) -> "EventHub":
        return self

    async def __aexit__(self, *_: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Stop the reader and give its connection back (at shutdown)."""
        for task in (self._tender, self._resubscribed):
            if task is not None:
                task.cancel()
        async with self._lock:
            await self._disconnect()
            FOLLOWED.dec(len(self._channels))
            self._channels.clear()

    async def follow(self, run_id: str, after: str) -> AsyncIterator[RunEvent]:
        """The run's events after the id `after`, until `run.finished`; at once nothing
        for a finished run whose end is at or before `after`, and nothing more when a
        running one ends, for an `after` past its end. Raises RunNotFound, and TooSlow for
        a follower that fell a buffer behind."""
        follower = _Follower(asyncio.Queue(maxsize=self._buffer))
        name = live_channel(run_id).encode()
        channel = self._join(name, follower)
        try:
            if channel.subscribing is not None:  # shielded: it serves every follower
                await asyncio.shield(channel.subscribing)
            await channel.subscribed.wait()
            last = after
            while True:  # what the stream holds, then the channel's, until resynced
                more = True
                while more:
                    batch = await self._store.events(run_id, last)
                    for event in batch.events:
                        yield event
                    if batch.ended:
                        return
                    last, more = batch.last, batch.more
                # Checked at the start and after every reconnection to Redis: a Redis that
                # lost the run's record (restarted without its last writes) ends the wait.
                if await self._ended(run_id) and last == after:
                    return
                async for event in self._live(follower, last):
                    if event.type == "run.finished" and _id(event.id) <= _id(last):
                        return  # `after` is past the run's end: it ended with nothing more
                    last = event.id
                    yield event
                    if event.type == "run.finished":
                        return
        finally:
            self._leave(name, follower)

    async def _ended(self, run_id: str) -> bool:
        """Whether the run has ended (with nothing past `after` in its stream: its
        `run.finished` is behind `after`); RunNotFound when its record is gone."""
        status = await self._store.status(run_id)
        if status is None:
            raise RunNotFound(run_id)
        return status in FINAL_STATUSES

    async def _live(self, follower: _Follower, last: str) -> AsyncIterator[RunEvent]:
        """The channel's events past `last`, until a resync is asked for; and its
        `run.finished` wherever it is, so that a follower from past the end sees the end."""
        seen = _id(last)
        while True:
            item = await follower.queue.get()
            if item is _Signal.SLOW:
                raise TooSlow("the client read the run's events too slowly")
            if item is _Signal.RESYNC:
                return
            if _id(item.id) <= seen and item.type != "run.finished":
                continue  # read already from the stream itself
            seen = _id(item.id)
            yield item

    def _join(self, name: bytes, follower: _Follower) -> _Channel:
        channel = self._channels.get(name)
        if channel is None:
            channel = self._channels[name] = _Channel()
            FOLLOWED.inc()
            channel.subscribing = asyncio.create_task(self._subscribe(name, channel))
        channel.followers.add(follower)
        self._idle.discard(name)
        return channel

    def _leave(self, name: bytes, follower: _Follower) -> None:
        channel = self._channels.get(name)
        if channel is None:
            return
        channel.followers.discard(follower)
        if channel.followers:
            return
        self._idle.add(name)
        if self._tender is None:
            self._tender = asyncio.create_task(self._tend())

    async def _subscribe(self, name: bytes, channel: _Channel) -> None:
        try:
            async with self._lock:
                pubsub = await self._connect()
                await _reconnecting_as_redis_error(pubsub.subscribe(name))
                await self._barrier(pubsub, channel.subscribed.set)
        except BaseException:
            if self._channels.get(name) is channel:
                del self._channels[name]  # the next follower tries again
                FOLLOWED.dec()
            raise
        finally:
            channel.subscribing = None

    async def _barrier(self, pubsub: PubSub, then: Callable[[], None]) -> None:
        self._pings += 1
        self._barriers.append((self._pings, then))
        await pubsub.ping(str(self._pings))

    async def _connect(self) -> PubSub:
        if self._pubsub is None:
            self._node = await pubsub_node(self._store.redis)
            pubsub = self._node.pubsub(
                ignore_subscribe_messages=True, push_handler_func=_as_message
            )
            await pubsub.connect()  # type: ignore[no-untyped-call]
            assert pubsub.connection is not None
            pubsub.connection.register_connect_callback(self._on_connect)
            self._pubsub = pubsub
            self._reader = asyncio.create_task(self._read(pubsub))
        return self._pubsub

    async def _read(self, pubsub: PubSub) -> None:
        """Hand out the channels' messages (until the last channel is unsubscribed)."""
        while True:
            try:
                message = await pubsub.get_message(timeout=None)
            except RedisError as exc:
                log.warning("following runs' events failed (%s); retrying", type(exc).__name__)
                await asyncio.sleep(0.5)
                continue
            if message is None:
                continue
            if message["type"] == "message":
                self._hand_out(message["channel"], message["data"])
            elif message["type"] == "pong" and message["data"].isdigit():
                self._passed(int(message["data"]))

    async def _tend(self) -> None:
        """Unsubscribe the channels nobody follows any more (a moment later, so that the
        followers of a run that ends go in one command); once none is left, stop reading
        and give the connection back."""
        await asyncio.sleep(TEND_S)
        self._tender = None
        async with self._lock:
            idle = [name for name in self._idle if not self._channels[name].followers]
            self._idle.clear()
            for name in idle:
                del self._channels[name]
            FOLLOWED.dec(len(idle))
            pubsub = self._pubsub
            if pubsub is None:
                return
            if idle:
                await pubsub.unsubscribe(*idle)
            if not self._channels and not self._barriers:
                await self._disconnect()

    async def _disconnect(self) -> None:
        """With the lock held."""
        reader, pubsub = self._reader, self._pubsub
        self._reader = self._pubsub = None
        if reader is not None:
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reader
        if pubsub is not None:
            if pubsub.connection is not None:
                pubsub.connection.deregister_connect_callback(self._on_connect)
            await pubsub.aclose()
        node, self._node = self._node, None
        if node is not None and node is not self._store.redis:
            await node.aclose()

    def _on_connect(self, connection: Any) -> None:
        # redis-py has subscribed the channels again; what was published meanwhile is lost
        # to them: once Redis has taken those SUBSCRIBEs, every follower catches up.
        if self._resubscribed is None or self._resubscribed.done():
            self._resubscribed = asyncio.create_task(self._after_reconnect())

    async def _after_reconnect(self) -> None:
        async with self._lock:
            if self._pubsub is not None:
                await self._barrier(self._pubsub, self._resync)

    def _resync(self) -> None:
        RESYNCS.inc()
        for channel in self._channels.values():
            for follower in list(channel.followers):
                _offer(follower, _Signal.RESYNC)

    def _passed(self, ping: int) -> None:
        while self._barriers and self._barriers[0][0] <= ping:
            self._barriers.popleft()[1]()

    def _hand_out(self, name: bytes, message: bytes) -> None:
        channel = self._channels.get(name)
        if channel is None:
            return
        event = decode_live(message)
        if event is None:
            return
        for follower in list(channel.followers):
            _offer(follower, event)


async def _reconnecting_as_redis_error(command: Awaitable[Any]) -> Any:
    """`command` on the pub/sub connection, which the reader may be reconnecting at the
    same moment (Redis restarted): redis-py then has two coroutines read the new socket,
    and the second gets a RuntimeError. To its caller that is Redis failing, as it is."""
    try:
        return await command
    except RuntimeError as exc:
        raise ConnectionError(f"the pub/sub connection is reconnecting ({exc})") from exc


async def _as_message(response: Any) -> Any:
    """Pub/sub messages as they are, to `get_message` (redis-py's default also logs each)."""
    return response


def _offer(follower: _Follower, item: RunEvent | _Signal) -> None:
    if follower.slow:
        return
    try:
        follower.queue.put_nowait(item)
    except asyncio.QueueFull:
        # Dropped whole, not with a gap: it resumes from the last event it took.
        follower.slow = True
        CUT_OFF.inc()
        while not follower.queue.empty():
            follower.queue.get_nowait()
        follower.queue.put_nowait(_Signal.SLOW)


def _id(entry: str) -> tuple[int, int]:
    ms, _, seq = entry.partition("-")
    return int(ms), int(seq or 0)
