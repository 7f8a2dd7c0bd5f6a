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

`RunStore` is the only code that touches these keys: it owns the scripts (`scripts/*.lua`),
packs their arguments and decodes their replies into types (`replies`). Its submitters'
half is `runs` (the client speaks to it), its workers' half `leases` (the worker's); the
layout is `keys`.
"""

from hypereyes_orchestrator.store.codec import decode_live, dumps
from hypereyes_orchestrator.store.keys import (
    EVENTS_MAXLEN,
    GROUP,
    LIVE,
    RUN_ID,
    RUN_TTL_S,
    STREAM,
    SUBMIT_INTERRUPTED,
    SUBMITTING,
    WORKERS,
    events_key,
    live_channel,
    run_id_of,
    run_key,
)
from hypereyes_orchestrator.store.leases import Leases
from hypereyes_orchestrator.store.replies import (
    Backlog,
    Cancelled,
    Claim,
    Delivery,
    Ended,
    EventBatch,
    Release,
    RunNotFound,
    Started,
)
from hypereyes_orchestrator.store.runs import Runs
from hypereyes_orchestrator.store.scripts import EMIT


class RunStore(Runs, Leases):
    """Runs in Redis, as typed operations: the submitters' (`Runs`) and the workers'
    (`Leases`)."""


__all__ = [
    "EMIT",
    "EVENTS_MAXLEN",
    "GROUP",
    "LIVE",
    "RUN_ID",
    "RUN_TTL_S",
    "STREAM",
    "SUBMITTING",
    "SUBMIT_INTERRUPTED",
    "WORKERS",
    "Backlog",
    "Cancelled",
    "Claim",
    "Delivery",
    "Ended",
    "EventBatch",
    "Release",
    "RunNotFound",
    "RunStore",
    "Started",
    "decode_live",
    "dumps",
    "events_key",
    "live_channel",
    "run_id_of",
    "run_key",
]
