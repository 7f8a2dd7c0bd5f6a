"""Runs in Redis: the layout, and every change of a run's state as one atomic script.

- `hx:runs`: the stream of run requests (`run`, `trace`), read by the consumer group
  `workers`. An entry stays pending while a worker runs it, is acked and deleted at the
  end, and is reclaimed by another worker when its owner stops renewing it.
- `hx:run:{id}`: a hash: `request`, `status` (`queued`, `running`, then the final one),
  `owner` (the worker running it), `attempts`, `state` (the checkpoint; at the end, the
  final state, which the SFT export rebuilds the conversation from), `turns`,
  `result`, `cancel`, Redis-clock times `created_ms`, `started_ms`, `finished_ms`.
- `hx:run:{id}:events`: the run's events (`type`, `data`), capped, expiring with the run.
- `hx:workers`: a sorted set of live workers, scored by when their heartbeat expires.

Every write that depends on who owns a run checks `owner` inside the script, so a worker
that lost a run (it stalled and was reclaimed) can't overwrite the new owner's work.
"""

import json
import re
from dataclasses import dataclass
from typing import Any

from redis.asyncio import Redis
from redis.commands.core import AsyncScript
from redis.exceptions import ResponseError

from hypereyes.redis_client import LUA_NOW_MS

STREAM = "hx:runs"
GROUP = "workers"
WORKERS = "hx:workers"
EVENTS_MAXLEN = 10_000
RUN_ID = re.compile(r"^[A-Za-z0-9_.:-]{1,100}$")


def run_key(run_id: str) -> str:
    return f"hx:run:{run_id}"


def events_key(run_id: str) -> str:
    return f"hx:run:{run_id}:events"


# KEYS: run, stream, events. ARGV[a…]: group, status, result, event data, ttl, events cap
_FINISH = (
    LUA_NOW_MS
    + """
local function finish(a)
  local entry = redis.call('HGET', KEYS[1], 'entry')
  redis.call('HSET', KEYS[1], 'status', ARGV[a + 1], 'result', ARGV[a + 2], 'finished_ms', now)
  redis.call('HDEL', KEYS[1], 'owner')
  redis.call('XACK', KEYS[2], ARGV[a], entry)
  redis.call('XDEL', KEYS[2], entry)
  redis.call('XADD', KEYS[3], 'MAXLEN', '~', ARGV[a + 5], '*',
             'type', 'run.finished', 'data', ARGV[a + 3])
  redis.call('EXPIRE', KEYS[1], ARGV[a + 4])
  redis.call('EXPIRE', KEYS[3], ARGV[a + 4])
end
"""
)

# KEYS: run, stream. ARGV: run id, request, trace, ttl. → {1 | 0 (it exists), entry}
SUBMIT = """
if redis.call('EXISTS', KEYS[1]) == 1 then return {0, redis.call('HGET', KEYS[1], 'entry')} end
local entry = redis.call('XADD', KEYS[2], '*', 'run', ARGV[1], 'trace', ARGV[3])
redis.call('HSET', KEYS[1], 'request', ARGV[2], 'status', 'queued', 'entry', entry,
           'created_ms', string.match(entry, '^(%d+)'), 'attempts', 0, 'turns', 0)
redis.call('EXPIRE', KEYS[1], ARGV[4])
return {1, entry}
"""

# KEYS: run. ARGV: worker, ttl. → {'missing'} | {'done'} | {'run', attempts, now, request,
# state, created_ms, cancel}
START = (
    LUA_NOW_MS
    + """
local status = redis.call('HGET', KEYS[1], 'status')
if not status then return {'missing'} end
if status ~= 'queued' and status ~= 'running' then return {'done'} end
redis.call('HSET', KEYS[1], 'owner', ARGV[1], 'status', 'running')
redis.call('HSETNX', KEYS[1], 'started_ms', now)
local attempts = redis.call('HINCRBY', KEYS[1], 'attempts', 1)
redis.call('EXPIRE', KEYS[1], ARGV[2])
local f = redis.call('HMGET', KEYS[1], 'request', 'state', 'created_ms', 'cancel')
return {'run', attempts, now, f[1], f[2] or '', f[3], f[4] or ''}
"""
)

# KEYS: run. ARGV: worker, state, turns, ttl. → -1 (not ours), 0, 1 (cancel requested)
CHECKPOINT = """
if redis.call('HGET', KEYS[1], 'owner') ~= ARGV[1] then return -1 end
redis.call('HSET', KEYS[1], 'state', ARGV[2], 'turns', ARGV[3])
redis.call('EXPIRE', KEYS[1], ARGV[4])
return redis.call('HEXISTS', KEYS[1], 'cancel')
"""

# KEYS: run, events. ARGV: worker, type, data, ttl, cap. An event of the run's owner only,
# so a worker that lost the run can't interleave its events. → -1 (not ours), 1
EMIT = """
if redis.call('HGET', KEYS[1], 'owner') ~= ARGV[1] then return -1 end
redis.call('XADD', KEYS[2], 'MAXLEN', '~', ARGV[5], '*', 'type', ARGV[2], 'data', ARGV[3])
redis.call('EXPIRE', KEYS[2], ARGV[4])
return 1
"""

# KEYS: run, stream. ARGV: worker, group, entry. Renews the entry's claim (its idle time
# restarts) only while the run is still ours. → -1 (not ours), 0, 1 (cancel requested)
HEARTBEAT = """
if redis.call('HGET', KEYS[1], 'owner') ~= ARGV[1] then return -1 end
redis.call('XCLAIM', KEYS[2], ARGV[2], ARGV[1], 0, ARGV[3], 'JUSTID')
return redis.call('HEXISTS', KEYS[1], 'cancel')
"""

# KEYS: run, stream. ARGV: worker, group, entry, idle ms. Hands a run back (a worker that
# shuts down): its entry looks abandoned at once, so the next reclaim takes it; a hand-back
# is not a failed attempt.
RELEASE = """
if redis.call('HGET', KEYS[1], 'owner') ~= ARGV[1] then return 0 end
redis.call('HDEL', KEYS[1], 'owner')
redis.call('HINCRBY', KEYS[1], 'attempts', -1)
redis.call('XCLAIM', KEYS[2], ARGV[2], ARGV[1], 0, ARGV[3], 'IDLE', ARGV[4], 'JUSTID')
return 1
"""

# KEYS: run, stream, events. ARGV: worker, _FINISH's, the final state. → 1, or 0 (not ours)
FINISH = (
    _FINISH
    + """
if redis.call('HGET', KEYS[1], 'owner') ~= ARGV[1] then return 0 end
if ARGV[8] ~= '' then redis.call('HSET', KEYS[1], 'state', ARGV[8]) end
finish(2)
return 1
"""
)

# KEYS: run, stream, events. ARGV: the worker-less _FINISH's. A queued run ends here; a
# running one is flagged for its worker. → 'missing' | 'cancelled' | 'requested' | status
CANCEL = (
    _FINISH
    + """
local status = redis.call('HGET', KEYS[1], 'status')
if not status then return 'missing' end
if status == 'queued' then
  finish(1)
  return 'cancelled'
end
if status == 'running' then
  redis.call('HSET', KEYS[1], 'cancel', '1')
  return 'requested'
end
return status
"""
)


@dataclass(frozen=True)
class Scripts:
    submit: AsyncScript
    start: AsyncScript
    checkpoint: AsyncScript
    emit: AsyncScript
    heartbeat: AsyncScript
    release: AsyncScript
    finish: AsyncScript
    cancel: AsyncScript

    @classmethod
    def register(cls, redis: "Redis") -> "Scripts":
        return cls(
            *(
                redis.register_script(s)
                for s in (SUBMIT, START, CHECKPOINT, EMIT, HEARTBEAT, RELEASE, FINISH, CANCEL)
            )
        )


async def ensure_group(redis: "Redis") -> None:
    """Create the consumer group (and the stream) unless they exist: idempotent."""
    try:
        await redis.xgroup_create(STREAM, GROUP, id="0", mkstream=True)
    except ResponseError as exc:
        if "BUSYGROUP" not in str(exc):
            raise


async def redis_now_ms(redis: "Redis") -> int:
    seconds, micros = await redis.time()
    return int(seconds) * 1000 + int(micros) // 1000


def dumps(data: Any) -> str:
    return json.dumps(data, ensure_ascii=False, separators=(",", ":"))
