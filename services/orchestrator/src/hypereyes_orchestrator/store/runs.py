"""The submitters' half of the store: queue a run, read it and its events, cancel it, and
what admission reads of the queue."""

import contextlib
import time
from collections.abc import Sequence
from typing import Any

from redis.exceptions import RedisError

from hypereyes_api.events import RunEvent
from hypereyes_api.runs import FINAL_STATUSES, RunInfo, RunRequest, RunResult
from hypereyes_orchestrator.state import RunState
from hypereyes_orchestrator.store.base import StoreBase
from hypereyes_orchestrator.store.codec import (
    dumps,
    event_of,
    finished_event,
    read_again,
    seconds_of,
    text_of,
)
from hypereyes_orchestrator.store.keys import (
    EVENTS_MAXLEN,
    EVENTS_PER_READ,
    GROUP,
    STREAM,
    SUBMIT_INTERRUPTED,
    SUBMIT_LEFT_AFTER_MS,
    SUBMITTING,
    WORKERS,
    events_key,
    run_key,
)
from hypereyes_orchestrator.store.replies import Backlog, Cancelled, Ended, EventBatch, RunNotFound

_FIELDS = ("request", "status", "attempts", "turns", "created_ms", "started_ms", "finished_ms")


class Runs(StoreBase):
    """Runs as their submitters see them (the gateway, through the client)."""

    async def submit(self, run_id: str, request: RunRequest, trace: dict[str, str]) -> bool:
        """Queue a run; False when the id exists already (nothing more is queued). A
        submit that fails leaves no run behind to wait for an entry never queued: it
        deletes the run, or the same submit tried again queues it, or a worker ends it
        (`settle_submits`)."""
        key = run_key(run_id)
        await self.redis.zadd(SUBMITTING, {run_id: int(time.time() * 1000)})
        made = text_of(await self._submit(keys=[key], args=[request.model_dump_json(), self.ttl_s]))
        if made == "exists":
            return False
        try:
            async with self.redis.pipeline(transaction=True) as pipe:
                pipe.xadd(STREAM, {"run": run_id, "trace": dumps(trace)})
                pipe.zrem(SUBMITTING, run_id)
                added, _ = await pipe.execute()
            entry = text_of(added)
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
            finished_event(result),
            self.ttl_s,
            EVENTS_MAXLEN,
        ]
        ended = 0
        for run_id in map(text_of, stale):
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

        fields, cancel, result = await read_again(read)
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
            created_at=seconds_of(values["created_ms"]) or 0.0,
            started_at=seconds_of(values["started_ms"]),
            finished_at=seconds_of(values["finished_ms"]),
            cancel_requested=bool(cancel),
            result=parsed,
        )

    async def status(self, run_id: str) -> str | None:
        """`queued`, `running`, a final status, or None: no such run."""
        status = await read_again(lambda: self.redis.hget(run_key(run_id), "status"))
        return text_of(status) if status is not None else None

    async def events(self, run_id: str, after: str) -> EventBatch:
        """The run's events after the id `after` now in its stream (one read's worth: see
        `more`); it waits for none (following is `follow`'s)."""
        stream: dict[Any, Any] = {events_key(run_id): after}
        reply: Any = await read_again(lambda: self.redis.xread(stream, count=EVENTS_PER_READ))
        entries = reply[0][1] if reply else []
        events: list[RunEvent] = []
        last = after
        for entry, fields in entries:
            last = entry.decode()
            event = event_of(last, fields.get(b"data"))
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
                finished_event(result),
                self.ttl_s,
                EVENTS_MAXLEN,
            ],
        )
        outcome: Cancelled = answer[0].decode()
        if outcome == "cancelled":
            await self.drop(text_of(answer[1]), ended_ms=int(answer[2]))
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
