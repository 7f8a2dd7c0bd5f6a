"""Runs in Redis: the layout, and every change of a run's state as atomic scripts.

- `hx:{runs}`: the stream of run requests (`run`, `trace`), read by the consumer group
  `workers`. An entry stays pending while a worker runs it, is acked and deleted at the
  end, and is reclaimed by another worker when its owner stops renewing it.
- `hx:run:{id}`: a hash: `request`, `status` (`queued`, `running`, then the final one),
  `entry` (its stream entry), `owner` (the worker running it), `attempts` (deliveries),
  `state` (the checkpoint; at the end, the final state, which the SFT export rebuilds the
  conversation from), `turns`, `result`, `cancel`, Redis-clock times `created_ms`,
  `started_ms`, `finished_ms`; and `strikes` (take-overs since the run last finished a
  turn) with `taken_from` (a JSON list of the workers they were taken from, each of which
  may refund its own).
- `hx:run:{id}:events`: the run's events (`type`, `data`), capped, expiring with the run.
  The script that appends one also publishes it on the channel `hx:run:{id}:live`
  (`{entry id} {data}`), so that followers get it at once (`follow`); the stream is the
  record, the channel only the fast path.
- `hx:{runs}:workers`: a sorted set of live workers, scored by when their heartbeat
  expires; `hx:{runs}:finished:{bucket}`, runs ended per 10 s (the drain rate).

The braces are literal: hash tags. A run's keys share its id's, so each run lives whole
on one shard of a Redis Cluster, and runs spread over all of them; the queue's keys share
`{runs}`, one shard's. So every script touches one shard: a change of a run's state is
one script on the run's keys, and where the queue must follow (an entry acked, handed
back), a second step on the queue's keys, ordered so that an interruption between the two
leaves what the worker already handles: a finished run whose entry is still pending is
dropped by the next worker to read it; an entry with no run record is dropped.

Every write that depends on who owns a run checks `owner` inside the script, so a worker
that lost a run (it stalled and was reclaimed) can't overwrite the new owner's work.

`RunStore` is the only code that touches these keys: it owns the scripts, packs their
arguments and decodes their replies into types. The client (submitters) and the worker
speak to it.
"""

import contextlib
import json
import re
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple, TypeVar

from pydantic import BaseModel, ValidationError
from redis.exceptions import ConnectionError, RedisError, ResponseError

from hypereyes.redis_client import LUA_NOW_MS, RedisClient
from hypereyes_orchestrator.api import FINAL_STATUSES, RunInfo, RunRequest, RunResult
from hypereyes_orchestrator.events import EVENT, Event, RunEvent, RunFinished
from hypereyes_orchestrator.state import RunState

STREAM = "hx:{runs}"
GROUP = "workers"
WORKERS = "hx:{runs}:workers"
EVENTS_MAXLEN = 10_000
EVENTS_PER_READ = 100
RUN_TTL_S = 86_400
"""How long a run, its events and its images are kept by default (`ORCH_RUN_TTL_S`)."""
RUN_ID = re.compile(r"^[A-Za-z0-9_.:-]{1,100}$")
_FIELDS = ("request", "status", "attempts", "turns", "created_ms", "started_ms", "finished_ms")


def run_key(run_id: str) -> str:
    return f"hx:run:{{{run_id}}}"


def run_id_of(key: str) -> str | None:
    """The run whose record `key` is (`run_key`'s inverse); None for any other key."""
    match = _RUN_KEY.fullmatch(key)
    return match[1] if match else None


_RUN_KEY = re.compile(r"hx:run:\{(.+)\}")


def events_key(run_id: str) -> str:
    return f"hx:run:{{{run_id}}}:events"


LIVE = ":live"


def live_channel(run_id: str) -> str:
    """Where the run's events are published as they are appended (`run_key` + `LIVE`)."""
    return f"{run_key(run_id)}{LIVE}"


SUBMITTING = "hx:{runs}:submitting"
"""Runs being submitted (id → when, ms by the submitter's clock), until their entry is
queued. A submit interrupted in between (its submitter killed, Redis lost) leaves a run
queued that no entry will ever start, and its id here: a worker ends that run."""
SUBMIT_LEFT_AFTER_MS = 30_000
"""A submit this old that has not queued its entry was interrupted."""
SUBMIT_INTERRUPTED = (
    "its submission was interrupted before it was queued (the submitter was answered with "
    "an error, or never answered); it never ran"
)
FINISHED = "hx:{runs}:finished:"
"""Runs ended, counted per 10-second bucket (`{FINISHED}{ms // BUCKET_MS}`): the queue's
drain rate, for admission."""
BUCKET_MS = 10_000
DRAIN_WINDOW_MS = 60_000

# KEYS: run, events. ARGV[a…]: status, result, event data, ttl, events cap. Ends the run;
# its stream entry is acked after, on the queue's shard (`RunStore.drop`).
_FINISH = (
    LUA_NOW_MS
    + f"local LIVE = '{LIVE}'\n"
    + """
local function finish(a)
  redis.call('HSET', KEYS[1], 'status', ARGV[a], 'result', ARGV[a + 1], 'finished_ms', now)
  redis.call('HDEL', KEYS[1], 'owner')
  local event = redis.call('XADD', KEYS[2], 'MAXLEN', '~', ARGV[a + 4], '*',
                          'type', 'run.finished', 'data', ARGV[a + 2])
  redis.call('PUBLISH', KEYS[1] .. LIVE, event .. ' ' .. ARGV[a + 2])
  redis.call('EXPIRE', KEYS[1], ARGV[a + 3])
  redis.call('EXPIRE', KEYS[2], ARGV[a + 3])
end
"""
)

# KEYS: run. ARGV: request, ttl. → 'new' | 'enqueue' (it exists, queued, with no entry
# yet: a submit that failed half-way, tried again) | 'exists'. Its entry is queued after,
# then bound (BIND): a worker that reads the entry first finds the run.
SUBMIT = (
    LUA_NOW_MS
    + """
if redis.call('EXISTS', KEYS[1]) == 1 then
  local f = redis.call('HMGET', KEYS[1], 'status', 'entry')
  if f[1] == 'queued' and not f[2] then return 'enqueue' end
  return 'exists'
end
redis.call('HSET', KEYS[1], 'request', ARGV[1], 'status', 'queued', 'created_ms', now,
           'attempts', 0, 'turns', 0)
redis.call('EXPIRE', KEYS[1], ARGV[2])
return 'new'
"""
)

# KEYS: run. ARGV: entry. A run has one entry for good: the first bound (here, or by the
# worker that starts it). → 1, or 0 (another is, or the run is gone: this one is extra)
BIND = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
local bound = redis.call('HGET', KEYS[1], 'entry')
if bound then return bound == ARGV[1] and 1 or 0 end
redis.call('HSET', KEYS[1], 'entry', ARGV[1])
return 1
"""

# The workers a run's strikes were taken from, a JSON list in `taken_from` (a name alone
# before: read as a list of one).
_TAKEN_FROM = """
local function taken_from(key)
  local raw = redis.call('HGET', key, 'taken_from')
  if not raw then return {} end
  local ok, list = pcall(cjson.decode, raw)
  if ok and type(list) == 'table' then return list end
  return {raw}
end
"""

# KEYS: run. ARGV: worker, ttl, entry. A run still owned by another worker is taken over
# (its owner stopped renewing it): a strike, until the run next finishes a turn. Its own
# owner starting it again (it left it when Redis failed) takes nothing over. An entry
# other than the run's own (queued twice) starts nothing.
# → {'missing'} | {'done'} | {'stale'} | {'run', attempts, now, request, state,
# created_ms, cancel, strikes, taken over (1 | 0), started_ms (its first start)}
START = (
    LUA_NOW_MS
    + _TAKEN_FROM
    + """
local status = redis.call('HGET', KEYS[1], 'status')
if not status then return {'missing'} end
if status ~= 'queued' and status ~= 'running' then return {'done'} end
local bound = redis.call('HGET', KEYS[1], 'entry')
if bound and bound ~= ARGV[3] then return {'stale'} end
if not bound then redis.call('HSET', KEYS[1], 'entry', ARGV[3]) end
local owner = redis.call('HGET', KEYS[1], 'owner')
local taken = 0
if status == 'running' and owner and owner ~= ARGV[1] then
  redis.call('HINCRBY', KEYS[1], 'strikes', 1)
  local from = taken_from(KEYS[1])
  table.insert(from, owner)
  redis.call('HSET', KEYS[1], 'taken_from', cjson.encode(from))
  taken = 1
end
redis.call('HSET', KEYS[1], 'owner', ARGV[1], 'status', 'running')
redis.call('HSETNX', KEYS[1], 'started_ms', now)
local attempts = redis.call('HINCRBY', KEYS[1], 'attempts', 1)
redis.call('EXPIRE', KEYS[1], ARGV[2])
local f = redis.call('HMGET', KEYS[1], 'request', 'state', 'created_ms', 'cancel', 'strikes',
                     'started_ms')
return {'run', attempts, now, f[1], f[2] or '', f[3], f[4] or '', f[5] or '0', taken, f[6]}
"""
)

# KEYS: run. ARGV: worker. A worker that finds a run taken from it was alive (paused, or
# too slow to renew, or cut off from Redis): the take-over was not the run's doing, and
# its strike is undone, once, whoever holds the run now (it may have been taken over
# again since). → 1 | 0 (not taken from it since the run's last turn, or refunded already)
REFUND = (
    _TAKEN_FROM
    + """
local from = taken_from(KEYS[1])
for i, worker in ipairs(from) do
  if worker == ARGV[1] then
    table.remove(from, i)
    if #from == 0 then
      redis.call('HDEL', KEYS[1], 'taken_from')
    else
      redis.call('HSET', KEYS[1], 'taken_from', cjson.encode(from))
    end
    if tonumber(redis.call('HGET', KEYS[1], 'strikes') or '0') > 0 then
      redis.call('HINCRBY', KEYS[1], 'strikes', -1)
    end
    return 1
  end
end
return 0
"""
)

# KEYS: run. ARGV: worker, state, turns, ttl. → -1 (not ours), 0, 1 (cancel requested)
CHECKPOINT = """
if redis.call('HGET', KEYS[1], 'owner') ~= ARGV[1] then return -1 end
redis.call('HSET', KEYS[1], 'state', ARGV[2], 'turns', ARGV[3])
redis.call('HDEL', KEYS[1], 'strikes', 'taken_from')
redis.call('EXPIRE', KEYS[1], ARGV[4])
return redis.call('HEXISTS', KEYS[1], 'cancel')
"""

# KEYS: run, events. ARGV: worker, type, data, ttl, cap. An event of the run's owner only,
# so a worker that lost the run can't interleave its events. → -1 (not ours), its id
EMIT = (
    f"local LIVE = '{LIVE}'\n"
    + """
if redis.call('HGET', KEYS[1], 'owner') ~= ARGV[1] then return -1 end
local event = redis.call('XADD', KEYS[2], 'MAXLEN', '~', ARGV[5], '*',
                         'type', ARGV[2], 'data', ARGV[3])
redis.call('EXPIRE', KEYS[2], ARGV[4])
redis.call('PUBLISH', KEYS[1] .. LIVE, event .. ' ' .. ARGV[3])
return event
"""
)

# KEYS: run. ARGV: worker, why. Hands a run back (its entry is then marked idle, so the
# next reclaim takes it). A worker shutting down gives it up (not an attempt); one whose
# task for it failed counts a strike against it now (whoever starts it next, this worker
# too); one cut off from Redis under it did neither: an attempt, no strike. → 1, or 0
# (not ours)
RELEASE = """
if redis.call('HGET', KEYS[1], 'owner') ~= ARGV[1] then return 0 end
redis.call('HDEL', KEYS[1], 'owner')
if ARGV[2] == 'failed' then
  redis.call('HINCRBY', KEYS[1], 'strikes', 1)
elseif ARGV[2] == 'shutdown' then
  redis.call('HINCRBY', KEYS[1], 'attempts', -1)
end
return 1
"""

# KEYS: stream. ARGV: worker, group, idle ms, entries. Sets the idle time of the entries
# still pending with `worker` (one reclaimed by another meanwhile is left to it): 0 keeps
# them from the next reclaim, past the visibility timeout hands them to it. → those entries
KEEP = """
local kept = {}
for i = 4, #ARGV do
  local p = redis.call('XPENDING', KEYS[1], ARGV[2], ARGV[i], ARGV[i], 1)
  if p[1] and p[1][2] == ARGV[1] then
    redis.call('XCLAIM', KEYS[1], ARGV[2], ARGV[1], 0, ARGV[i], 'IDLE', ARGV[3], 'JUSTID')
    table.insert(kept, ARGV[i])
  end
end
return kept
"""

# KEYS: run, events. ARGV: worker, _FINISH's, the final state. → {1, now}, or {0} (not ours)
FINISH = (
    _FINISH
    + """
if redis.call('HGET', KEYS[1], 'owner') ~= ARGV[1] then return {0} end
if ARGV[7] ~= '' then redis.call('HSET', KEYS[1], 'state', ARGV[7]) end
finish(2)
return {1, now}
"""
)

# KEYS: run, events. ARGV: _FINISH's. A queued run ends here; a running one is flagged for
# its worker. → {'missing'} | {'cancelled', entry, now} | {'requested'} | {'finished'}
CANCEL = (
    _FINISH
    + """
local status = redis.call('HGET', KEYS[1], 'status')
if not status then return {'missing'} end
if status == 'queued' then
  finish(1)
  return {'cancelled', redis.call('HGET', KEYS[1], 'entry') or '', now}
end
if status == 'running' then
  redis.call('HSET', KEYS[1], 'cancel', '1')
  return {'requested'}
end
return {'finished'}
"""
)


# KEYS: run, events. ARGV: _FINISH's. Ends a run an interrupted submit left queued with
# no entry. → 1, or 0 (it has its entry, has started or ended, or is gone)
SETTLE = (
    _FINISH
    + """
if redis.call('HGET', KEYS[1], 'status') ~= 'queued' then return 0 end
if redis.call('HEXISTS', KEYS[1], 'entry') == 1 then return 0 end
finish(1)
return 1
"""
)

# KEYS: workers, stream. ARGV: group. What admission needs, in one round trip by the
# server's clock. → {live workers, stream length, pending, runs ended, over how many ms}
ADMISSION = (
    LUA_NOW_MS
    + f"local FINISHED, BUCKET_MS, DRAIN_WINDOW_MS = '{FINISHED}', {BUCKET_MS}, {DRAIN_WINDOW_MS}\n"
    + """
local live = redis.call('ZCOUNT', KEYS[1], now, '+inf')
local length = redis.call('XLEN', KEYS[2])
local pending = 0
local summary = redis.pcall('XPENDING', KEYS[2], ARGV[1])
if type(summary) == 'table' and not summary.err then pending = summary[1] end
-- The window's full buckets and the current one, so far: the last minute and a bit, or
-- less when runs began to end within it (a new or long-idle system is not slower for
-- the quiet part of the minute); never less than one bucket.
local current = math.floor(now / BUCKET_MS)
local ended, since = 0, nil
for b = current - DRAIN_WINDOW_MS / BUCKET_MS, current do
  local n = tonumber(redis.call('GET', FINISHED .. b) or 0)
  if n > 0 and not since then since = b * BUCKET_MS end
  ended = ended + n
end
return {live, length, pending, ended, math.max(BUCKET_MS, now - (since or now))}
"""
)


class RunNotFound(LookupError):
    """No such run (never submitted, or expired)."""


class Backlog(BaseModel):
    waiting: int
    """Submitted, not yet delivered to a worker."""
    running: int
    """Delivered to a worker, not finished."""
    drain_per_s: float = 0.0
    """Runs ended per second (all workers) over the last minute, or since runs began to end
    within it (at least 10 s): how fast the queue moves."""

    def wait_s(self) -> float | None:
        """How long a run queued now would wait for a worker, at the recent pace; None
        with no pace to go by (nothing ended in the last minute)."""
        return self.waiting / self.drain_per_s if self.drain_per_s > 0 else None


Claim = Literal["held", "cancel", "lost"]
"""A worker's hold on a run: still its own, its own with a cancellation asked, or taken
over by another worker (stop at once)."""
Cancelled = Literal["missing", "cancelled", "requested", "finished"]
"""A cancellation: no such run, ended while queued, flagged for its worker, or the run had
already finished."""
Release = Literal["shutdown", "failed", "cut_off"]
"""Why a worker hands a run back: it is shutting down (not an attempt), its task for the
run failed (a strike), or Redis failed under it (an attempt, no strike)."""


@dataclass(frozen=True)
class Delivery:
    """A stream entry given to a worker: a run to start, or resume."""

    entry: str
    run_id: str | None
    """None for an entry that names no valid run (to be dropped)."""
    trace: dict[str, str]


@dataclass(frozen=True)
class Started:
    """The run is this worker's now."""

    attempts: int
    now_ms: int
    created_ms: int
    first_started_ms: int
    """When a worker first started it: its time queued ended then, whatever came after."""
    cancel_requested: bool
    request_json: bytes
    checkpoint_json: bytes | None
    strikes: int = 0
    """Take-overs since the run last finished a turn (this one included): its workers
    stopped, or failed in their task for it, with no progress in between."""
    taken_over: bool = False
    """This start took the run over from a worker that stopped renewing it."""

    def read(self) -> tuple[RunRequest, RunState]:
        """The request and the state to go on from (a fresh one before the first
        checkpoint). Raises ValidationError for one that can't be read."""
        request = RunRequest.model_validate_json(self.request_json)
        if self.checkpoint_json:
            return request, RunState.model_validate_json(self.checkpoint_json)
        return request, RunState(
            question=request.question, images=request.images, options=request.options
        )


@dataclass(frozen=True)
class EventBatch:
    events: list[RunEvent]
    last: str
    """The id to read on from (past entries that were not ours, too)."""
    ended: bool
    """`run.finished` was among them: nothing follows."""
    more: bool = False
    """The read stopped at its count: the stream may hold more past `last`."""


class Ended(NamedTuple):
    finished: frozenset[str]
    """Runs that ended (their record says so)."""
    missing: frozenset[str]
    """Runs with no record: expired, or not stored yet."""


class RunStore:
    """Runs in Redis, as typed operations. `ttl_s`: how long a run, its events and its
    images are kept (`ORCH_RUN_TTL_S`)."""

    def __init__(self, redis: RedisClient, *, ttl_s: int = RUN_TTL_S) -> None:
        self.redis = redis
        self.ttl_s = ttl_s
        register = redis.register_script
        self._submit, self._start, self._checkpoint = (
            register(x) for x in (SUBMIT, START, CHECKPOINT)
        )
        self._emit, self._release, self._refund, self._keep = (
            register(x) for x in (EMIT, RELEASE, REFUND, KEEP)
        )
        self._finish, self._cancel, self._bind = register(FINISH), register(CANCEL), register(BIND)
        self._settle = register(SETTLE)
        self._admission = register(ADMISSION)

    # Submitters

    async def submit(self, run_id: str, request: RunRequest, trace: dict[str, str]) -> bool:
        """Queue a run; False when the id exists already (nothing more is queued). A
        submit that fails leaves no run behind to wait for an entry never queued: it
        deletes the run, or the same submit tried again queues it, or a worker ends it
        (`settle_submits`)."""
        key = run_key(run_id)
        await self.redis.zadd(SUBMITTING, {run_id: int(time.time() * 1000)})
        made = _text(await self._submit(keys=[key], args=[request.model_dump_json(), self.ttl_s]))
        if made == "exists":
            return False
        try:
            async with self.redis.pipeline(transaction=True) as pipe:
                pipe.xadd(STREAM, {"run": run_id, "trace": dumps(trace)})
                pipe.zrem(SUBMITTING, run_id)
                added, _ = await pipe.execute()
            entry = _text(added)
        except BaseException:  # a Redis error, or the submitter cancelled
            if made == "new":
                with contextlib.suppress(RedisError):
                    await self.redis.delete(key)
            raise
        if int(await self._bind(keys=[key], args=[entry])) == 0:
            await self.drop(entry)  # a submit beside this one queued the run first
            return False
        return True

    async def settle_submits(self, *, left_after_ms: int = SUBMIT_LEFT_AFTER_MS) -> int:
        """End (failed, saying why) the runs that submits interrupted `left_after_ms` ago
        or more left queued with no entry; how many. No client was told of them as
        accepted, and they held their key's run slots."""
        cutoff = int(time.time() * 1000) - left_after_ms
        stale: list[Any] = await self.redis.zrangebyscore(SUBMITTING, "-inf", cutoff, 0, 100)
        if not stale:  # every tick of every worker: nothing more to do, nor to encode
            return 0
        result = RunResult.empty("failed", SUBMIT_INTERRUPTED)
        args: list[str | int] = [
            "failed",
            result.model_dump_json(),
            _finished(result),
            self.ttl_s,
            EVENTS_MAXLEN,
        ]
        ended = 0
        for run_id in map(_text, stale):
            keys = [run_key(run_id), events_key(run_id)]
            ended += int(await self._settle(keys=keys, args=args))
        await self.redis.zrem(SUBMITTING, *stale)
        return ended

    async def info(self, run_id: str) -> RunInfo:
        key = run_key(run_id)

        async def read() -> list[Any]:
            async with self.redis.pipeline(transaction=True) as pipe:
                pipe.hmget(key, _FIELDS)
                pipe.hexists(key, "cancel")
                pipe.hget(key, "result")
                return await pipe.execute()

        fields, cancel, result = await _read(read)
        values = dict(zip(_FIELDS, fields, strict=True))
        if values["request"] is None:
            raise RunNotFound(run_id)
        parsed = RunResult.model_validate_json(result) if result else None
        return RunInfo(
            id=run_id,
            status=values["status"].decode(),
            request=RunRequest.model_validate_json(values["request"]),
            attempts=int(values["attempts"] or 0),
            turns=len(parsed.trajectory) if parsed else int(values["turns"] or 0),
            created_at=_seconds(values["created_ms"]) or 0.0,
            started_at=_seconds(values["started_ms"]),
            finished_at=_seconds(values["finished_ms"]),
            cancel_requested=bool(cancel),
            result=parsed,
        )

    async def status(self, run_id: str) -> str | None:
        """`queued`, `running`, a final status, or None: no such run."""
        status = await _read(lambda: self.redis.hget(run_key(run_id), "status"))
        return _text(status) if status is not None else None

    async def events(self, run_id: str, after: str) -> EventBatch:
        """The run's events after the id `after` now in its stream (one read's worth: see
        `more`); it waits for none (following is `follow`'s)."""
        stream: dict[Any, Any] = {events_key(run_id): after}
        reply: Any = await _read(lambda: self.redis.xread(stream, count=EVENTS_PER_READ))
        entries = reply[0][1] if reply else []
        events: list[RunEvent] = []
        last = after
        for entry, fields in entries:
            last = entry.decode()
            event = _event(last, fields.get(b"data"))
            if event is not None:
                events.append(event)
            if fields.get(b"type") == b"run.finished":
                return EventBatch(events, last, ended=True)
        return EventBatch(events, last, ended=False, more=len(entries) == EVENTS_PER_READ)

    async def cancel(self, run_id: str) -> Cancelled:
        """End a queued run now, or flag a running one for its worker."""
        created, now_ms = await self.redis.hget(run_key(run_id), "created_ms"), 0
        if created is not None:
            now_ms = await self.now_ms()
        queue_s = max(0.0, (now_ms - int(created or 0)) / 1000)
        result = RunResult.empty(
            "cancelled", "cancelled before a worker started it", queue_s=queue_s
        )
        answer = await self._cancel(
            keys=[run_key(run_id), events_key(run_id)],
            args=[
                "cancelled",
                result.model_dump_json(),
                _finished(result),
                self.ttl_s,
                EVENTS_MAXLEN,
            ],
        )
        outcome: Cancelled = answer[0].decode()
        if outcome == "cancelled":
            await self.drop(_text(answer[1]), ended_ms=int(answer[2]))
        return outcome

    async def finished(self, run_ids: Sequence[str]) -> set[str]:
        """Which of these runs have ended, or no longer exist (expired)."""
        ended = await self.ended(run_ids)
        return set(ended.finished | ended.missing)

    async def ended(self, run_ids: Sequence[str]) -> Ended:
        """Which of these runs have ended, and which have no record: expired, or not
        stored yet (a submit still on its way); the ones queued or running are in neither."""
        async with self.redis.pipeline(transaction=False) as pipe:
            for run_id in run_ids:
                pipe.hget(run_key(run_id), "status")
            statuses = await pipe.execute()
        finished, missing = set(), set()
        for run_id, status in zip(run_ids, statuses, strict=True):
            if status is None:
                missing.add(run_id)
            elif status.decode() in FINAL_STATUSES:
                finished.add(run_id)
        return Ended(frozenset(finished), frozenset(missing))

    async def workers(self) -> list[str]:
        """The workers that renewed their runs within the visibility timeout."""
        names: list[Any] = await self.redis.zrangebyscore(WORKERS, await self.now_ms(), "+inf")
        return [name.decode() for name in names]

    async def backlog(self) -> Backlog:
        """The queue's depth and pace, for admission control and autoscaling."""
        return (await self.admission())[1]

    async def admission(self) -> tuple[int, Backlog]:
        """How many workers are alive, and the queue's depth and pace: one round trip."""
        live, length, pending, ended, span_ms = await self._admission(
            keys=[WORKERS, STREAM], args=[GROUP]
        )
        running = int(pending)
        backlog = Backlog(
            waiting=max(0, int(length) - running),
            running=running,
            drain_per_s=int(ended) / (int(span_ms) / 1000),
        )
        return int(live), backlog

    async def final(self, run_id: str) -> tuple[RunState | None, RunResult | None]:
        """A finished run's final state (None if it ended before its first turn) and result
        (None while it runs, or once it expired)."""
        state, result = await self.redis.hmget(run_key(run_id), ["state", "result"])
        if result is None:
            return None, None
        return (
            RunState.model_validate_json(state) if state else None,
            RunResult.model_validate_json(result),
        )

    async def now_ms(self) -> int:
        seconds, micros = await self.redis.time()
        return int(seconds) * 1000 + int(micros) // 1000

    # Workers

    async def ensure_group(self) -> None:
        """Create the consumer group (and the stream) unless they exist: idempotent."""
        try:
            await self.redis.xgroup_create(STREAM, GROUP, id="0", mkstream=True)
        except ResponseError as exc:
            if "BUSYGROUP" not in str(exc):
                raise

    async def deliveries(self, worker: str, count: int, *, block_ms: int) -> list[Delivery]:
        """New entries for `worker`, waiting up to `block_ms` for one."""
        try:
            reply: Any = await self.redis.xreadgroup(
                GROUP, worker, {STREAM: ">"}, count=count, block=block_ms
            )
        except ResponseError as exc:
            if "NOGROUP" not in str(exc):
                raise
            await self.ensure_group()  # first start, or the stream was deleted
            return []
        return [_delivery(entry, fields) for _, entries in reply or [] for entry, fields in entries]

    async def reclaim(
        self, worker: str, *, idle_ms: int, count: int, cursor: str
    ) -> tuple[str, list[Delivery]]:
        """Entries no worker renewed for `idle_ms`, now `worker`'s; and the scan's next
        cursor. An entry deleted meanwhile comes back with no run (to be dropped)."""
        next_cursor, claimed, *_ = await self.redis.xautoclaim(
            STREAM, GROUP, worker, idle_ms, start_id=cursor, count=count
        )
        return _text(next_cursor), [_delivery(entry, fields) for entry, fields in claimed]

    async def start(self, run_id: str, worker: str, entry: str) -> Started | None:
        """Take the run for `worker`, delivered as `entry`; None when it finished (say,
        cancelled while queued), no longer exists, or `entry` is not its own."""
        reply = await self._start(keys=[run_key(run_id)], args=[worker, self.ttl_s, entry])
        if reply[0] != b"run":
            return None
        return Started(
            attempts=int(reply[1]),
            now_ms=int(reply[2]),
            request_json=reply[3],
            checkpoint_json=reply[4] or None,
            created_ms=int(reply[5]),
            first_started_ms=int(reply[9]),
            cancel_requested=bool(reply[6]),
            strikes=int(reply[7]),
            taken_over=bool(reply[8]),
        )

    async def strikes_if_taken_over(self, run_id: str, worker: str) -> int | None:
        """The run's strikes so far if `worker` starting it now takes it over (it is still
        owned by another worker, which stopped renewing it); None if it does not."""
        status, owner, strikes = await self.redis.hmget(
            run_key(run_id), ["status", "owner", "strikes"]
        )
        if status != b"running" or owner is None or owner == worker.encode():
            return None
        return int(strikes or 0)

    async def keep(self, worker: str, entries: Sequence[str]) -> set[str]:
        """Keep entries `worker` holds but has not started (their idle time restarts), so
        that no other worker reclaims them meanwhile: those still its own."""
        return await self._set_idle(worker, entries, idle_ms=0)

    async def refund(self, run_id: str, worker: str) -> bool:
        """`worker` was alive when the run was taken from it: undo that take-over's strike."""
        return int(await self._refund(keys=[run_key(run_id)], args=[worker])) == 1

    async def checkpoint(self, run_id: str, worker: str, body: str, *, turns: int) -> Claim:
        """Save the run's state (`body`, a serialised `RunState`) as its checkpoint."""
        answer = await self._checkpoint(
            keys=[run_key(run_id)], args=[worker, body, turns, self.ttl_s]
        )
        return _claim(answer)

    async def emit(self, run_id: str, worker: str, event: Event) -> str | None:
        """Append (and publish) an event of the run's owner: its id; None when `worker`
        lost the run."""
        added = await self._emit(
            keys=[run_key(run_id), events_key(run_id)],
            args=[worker, event.type, event.model_dump_json(), self.ttl_s, EVENTS_MAXLEN],
        )
        return added.decode() if isinstance(added, bytes) else None

    async def renew(self, worker: str, runs: Sequence[tuple[str, str]]) -> list[Claim]:
        """Renew the claims of `runs` (run id, entry), in order: each is `lost` once
        another worker owns it, else its entry is `worker`'s again with its idle time
        restarted (even if another worker reclaimed it meanwhile: the run is still this
        one's, and that worker will find it so). Two round trips, whatever the number of
        runs (the runs' shards are read in one pipeline)."""
        async with self.redis.pipeline(transaction=False) as pipe:
            for run_id, _ in runs:
                pipe.hmget(run_key(run_id), ["owner", "cancel"])
            replies = await pipe.execute()
        mine = worker.encode()
        claims: list[Claim] = [
            "lost" if owner != mine else "cancel" if cancel else "held" for owner, cancel in replies
        ]
        held: list[Any] = [e for (_, e), claim in zip(runs, claims, strict=True) if claim != "lost"]
        if held:
            await self.redis.xclaim(STREAM, GROUP, worker, 0, held, justid=True)
        return claims

    async def release(
        self, run_id: str, worker: str, entry: str, *, idle_ms: int, why: Release = "shutdown"
    ) -> bool:
        """Hand a run back, resumed elsewhere at once: given up by a worker shutting down,
        `failed` in its task (a strike against the run), or left when Redis failed under
        it (`cut_off`: no strike)."""
        done = await self._release(keys=[run_key(run_id)], args=[worker, why])
        if int(done) != 1:
            return False
        await self.hand_back(worker, entry, idle_ms=idle_ms)
        return True

    async def finish(
        self, run_id: str, worker: str, entry: str, result: RunResult, state: RunState | None
    ) -> bool:
        """Store the result and the final state and append `run.finished`, in one step,
        then ack `entry`; False when `worker` lost the run."""
        done = await self._finish(
            keys=[run_key(run_id), events_key(run_id)],
            args=[
                worker,
                result.status,
                result.model_dump_json(),
                _finished(result),
                self.ttl_s,
                EVENTS_MAXLEN,
                state.model_dump_json() if state is not None else "",
            ],
        )
        if int(done[0]) != 1:
            return False
        await self.drop(entry, ended_ms=int(done[1]))
        return True

    async def drop(self, entry: str, *, ended_ms: int | None = None) -> None:
        """Ack and delete `entry` (none: a run cancelled as it was queued, its entry
        dropped when read); `ended_ms`: its run ended then, counted in the drain rate."""
        async with self.redis.pipeline(transaction=True) as pipe:
            if entry:
                pipe.xack(STREAM, GROUP, entry)
                pipe.xdel(STREAM, entry)
            if ended_ms is not None:
                done = f"{FINISHED}{ended_ms // BUCKET_MS}"
                pipe.incr(done)
                pipe.pexpire(done, DRAIN_WINDOW_MS + 2 * BUCKET_MS)
            await pipe.execute()

    async def hand_back(self, worker: str, entry: str, *, idle_ms: int) -> None:
        """An entry `worker` won't run: marked idle, so the next reclaim anywhere takes it
        (unless another worker reclaimed it already)."""
        await self._set_idle(worker, [entry], idle_ms=idle_ms)

    async def _set_idle(self, worker: str, entries: Sequence[str], *, idle_ms: int) -> set[str]:
        if not entries:
            return set()
        kept = await self._keep(keys=[STREAM], args=[worker, GROUP, idle_ms, *entries])
        return {_text(entry) for entry in kept}

    async def publish(self, worker: str, *, alive_ms: int) -> tuple[int, int]:
        """Mark `worker` alive for `alive_ms`, forget the dead; the group's (lag, pending)."""
        now_ms = await self.now_ms()
        async with self.redis.pipeline(transaction=False) as pipe:
            pipe.zadd(WORKERS, {worker: now_ms + alive_ms})
            pipe.zremrangebyscore(WORKERS, "-inf", now_ms)
            pipe.xinfo_groups(STREAM)
            *_, groups = await pipe.execute()
        for group in groups:
            if group.get("name") in (GROUP, GROUP.encode()):
                return int(group.get("lag") or 0), int(group.get("pending") or 0)
        return 0, 0

    async def leave(self, worker: str) -> None:
        """Forget `worker`, and delete its consumer once it holds nothing (restarts don't
        pile them up)."""
        await self.redis.zrem(WORKERS, worker)
        pending = await self.redis.xpending_range(
            STREAM, GROUP, min="-", max="+", count=1, consumername=worker
        )
        if not pending:
            await self.redis.xgroup_delconsumer(STREAM, GROUP, worker)


T = TypeVar("T")


async def _read(read: Callable[[], Awaitable[T]]) -> T:
    """A read, again on a fresh connection when the first found its connection dead (every
    pooled one is, after Redis restarts): a follower catching up after the restart then
    reads, rather than failing. Reads only — a write may have been done before its
    connection died, and must not be done twice."""
    try:
        return await read()
    except ConnectionError:
        return await read()


def dumps(data: Any) -> str:
    return json.dumps(data, ensure_ascii=False, separators=(",", ":"))


def _finished(result: RunResult) -> str:
    return RunFinished.model_validate(result, from_attributes=True).model_dump_json()


_CLAIMS: dict[int, Claim] = {-1: "lost", 0: "held", 1: "cancel"}


def _claim(answer: Any) -> Claim:
    return _CLAIMS[int(answer)]


def _event(entry: str, data: bytes | None) -> RunEvent | None:
    """An event read back (its id, its `data`); None for one that isn't ours."""
    if data is None:
        return None
    try:
        return RunEvent(id=entry, data=EVENT.validate_json(data))
    except ValidationError:
        return None  # not one of ours: skipped rather than ending the reader


def decode_live(message: bytes) -> RunEvent | None:
    """A message of a run's live channel (`{entry id} {data}`) as its event."""
    entry, _, data = message.partition(b" ")
    return _event(entry.decode(errors="replace"), data)


def _delivery(entry: bytes | str, fields: dict[bytes, bytes] | None) -> Delivery:
    run_id = (fields or {}).get(b"run", b"").decode(errors="replace")
    return Delivery(
        entry=_text(entry),
        run_id=run_id if RUN_ID.match(run_id) else None,
        trace=_carrier((fields or {}).get(b"trace", b"{}")),
    )


def _carrier(trace: bytes) -> dict[str, str]:
    try:
        carrier = json.loads(trace)
    except ValueError:
        return {}
    return {str(k): str(v) for k, v in carrier.items()} if isinstance(carrier, dict) else {}


def _text(value: bytes | str) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _seconds(ms: bytes | None) -> float | None:
    return int(ms) / 1000 if ms else None
