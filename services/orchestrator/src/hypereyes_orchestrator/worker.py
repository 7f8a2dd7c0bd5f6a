"""The durable worker: runs from the `hx:runs` stream, checkpointed, renewed, reclaimed.

A worker reads new entries through the consumer group (never more than
`ORCH_CONCURRENCY` runs at once) and, every `ORCH_HEARTBEAT_S`:

- renews the claim of each run it holds, and reads its cancellation flag;
- takes over entries no worker renewed for `ORCH_VISIBILITY_TIMEOUT_S` (a dead worker's)
  and resumes them from their last checkpoint: the interrupted turn runs again, no
  earlier one does;
- stops any run another worker took over from it (it had stalled past the timeout);
- publishes the queue's backlog and its own liveness (`hx:workers`).

On shutdown it stops reading, lets running runs finish for `ORCH_DRAIN_TIMEOUT_S`, then
hands the rest back so another worker resumes them at once.
"""

import asyncio
import contextlib
import functools
import json
import logging
import os
import secrets
import socket
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from opentelemetry import context as otel_context
from opentelemetry import propagate
from pydantic import ValidationError
from redis.asyncio import Redis
from redis.exceptions import RedisError, ResponseError

from hypereyes.imagestore import ImageStore
from hypereyes_orchestrator import metrics
from hypereyes_orchestrator.api import EventType, RunRequest, RunResult
from hypereyes_orchestrator.engine import Engine, RunAbandoned, RunHooks, result_of
from hypereyes_orchestrator.settings import OrchestratorSettings
from hypereyes_orchestrator.state import RunState
from hypereyes_orchestrator.store import (
    EVENTS_MAXLEN,
    GROUP,
    RUN_ID,
    STREAM,
    WORKERS,
    Scripts,
    dumps,
    ensure_group,
    events_key,
    redis_now_ms,
    run_key,
)

log = logging.getLogger(__name__)


@dataclass
class _Active:
    run_id: str
    entry: str
    task: asyncio.Task[None] | None = None
    cancel: asyncio.Event = field(default_factory=asyncio.Event)
    started: bool = False
    """Owned in Redis: only then is it renewed."""
    lost: bool = False


class Worker:
    def __init__(self, settings: OrchestratorSettings, redis: "Redis", engine: Engine) -> None:
        self.name = settings.ORCH_WORKER_NAME or (
            f"{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(3)}"
        )
        self._settings = settings
        self._redis = redis
        self._engine = engine
        self._scripts = Scripts.register(redis)
        self._images = ImageStore(redis, ttl_s=settings.ORCH_RUN_TTL_S)
        self._active: dict[str, _Active] = {}
        self._freed = asyncio.Event()
        self._stopping = asyncio.Event()
        self._last_tick = 0.0
        self._cursor = "0-0"
        self._tending: asyncio.Task[None] | None = None

    @property
    def active(self) -> int:
        return len(self._active)

    def ready(self) -> bool:
        """Renewing its runs: Redis answered within the last three heartbeats."""
        return time.monotonic() - self._last_tick < 3 * self._settings.ORCH_HEARTBEAT_S + 1

    async def serve(self) -> None:
        """Consume until `stop()`; tend (renew, reclaim, publish) until `stop()` is done,
        so that draining runs stay renewed and cancellable."""
        self._tending = asyncio.create_task(self._tend())
        await self._consume()

    async def stop(self) -> None:
        """Stop reading, let runs finish within the drain timeout, hand back the rest."""
        self._stopping.set()
        tasks = [a.task for a in self._active.values() if a.task is not None]
        if tasks:
            await asyncio.wait(tasks, timeout=self._settings.ORCH_DRAIN_TIMEOUT_S)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if self._tending is not None:
            self._tending.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._tending
        with contextlib.suppress(RedisError):
            await self._redis.zrem(WORKERS, self.name)
            await self._leave_group()

    async def _leave_group(self) -> None:
        """Delete this consumer once it holds nothing, so restarts don't pile them up."""
        pending = await self._redis.xpending_range(
            STREAM, GROUP, min="-", max="+", count=1, consumername=self.name
        )
        if not pending:
            await self._redis.xgroup_delconsumer(STREAM, GROUP, self.name)

    async def _consume(self) -> None:
        while not self._stopping.is_set():
            free = self._settings.ORCH_CONCURRENCY - len(self._active)
            if free <= 0:
                self._freed.clear()
                await self._wait(self._freed, 1.0)
                continue
            try:
                reply = await self._read(free)
                for _, entries in reply:
                    for entry, fields in entries:
                        await self._spawn(entry, fields)
            except RedisError as exc:
                log.warning("reading %s failed (%s); retrying", STREAM, exc)
                await self._wait(self._stopping, 1.0)
            except Exception:  # a bug must not stop the consumer for good
                log.exception("consuming %s failed; retrying", STREAM)
                await self._wait(self._stopping, 1.0)

    async def _read(self, count: int) -> Any:
        try:
            reply = await self._redis.xreadgroup(
                GROUP, self.name, {STREAM: ">"}, count=count, block=1000
            )
        except ResponseError as exc:
            if "NOGROUP" not in str(exc):
                raise
            await ensure_group(self._redis)  # first start, or the stream was deleted
            return []
        return reply or []

    async def _spawn(self, entry: bytes | str, fields: dict[bytes, bytes] | None) -> None:
        entry_id = entry.decode() if isinstance(entry, bytes) else entry
        run_id = (fields or {}).get(b"run", b"").decode(errors="replace")
        if not RUN_ID.match(run_id):
            log.warning("dropping stream entry %s: no valid run id", entry_id)
            await self._drop(entry_id)
            return
        if run_id in self._active:
            return
        if self._stopping.is_set() or len(self._active) >= self._settings.ORCH_CONCURRENCY:
            await self._hand_back(entry_id)  # read or reclaimed just as we filled up or left
            return
        active = _Active(run_id, entry_id)
        self._active[run_id] = active
        trace = (fields or {}).get(b"trace", b"{}")
        active.task = asyncio.create_task(self._execute(active, trace))

    async def _execute(self, active: _Active, trace: bytes) -> None:
        carrier = _carrier(trace)
        token = otel_context.attach(propagate.extract(carrier))
        try:
            await self._run(active)
        except RunAbandoned as exc:
            if active.lost:
                metrics.ABANDONED.inc()
            log.warning("run %s stopped here, left for another attempt: %s", active.run_id, exc)
        except RedisError as exc:  # the run stays pending: it is reclaimed and resumed
            log.warning("run %s: Redis failed (%s); left for reclaim", active.run_id, exc)
        except Exception:  # a bug: left pending, so it is retried until ORCH_MAX_ATTEMPTS
            log.exception(
                "run %s failed in its worker task; left for another attempt", active.run_id
            )
        except asyncio.CancelledError:
            if not active.lost:  # shutting down: hand it over, then let the cancel through
                await self._release(active)
                raise
            metrics.ABANDONED.inc()
            log.warning("run %s was taken over by another worker; stopped here", active.run_id)
        finally:
            otel_context.detach(token)
            self._active.pop(active.run_id, None)
            self._freed.set()

    async def _run(self, active: _Active) -> None:
        reply = await self._scripts.start(
            keys=[run_key(active.run_id)], args=[self.name, self._settings.ORCH_RUN_TTL_S]
        )
        if reply[0] != b"run":  # finished (say, cancelled while queued) or expired
            await self._drop(active.entry)
            return
        active.started = True
        attempts, now_ms = int(reply[1]), int(reply[2])
        hooks = _Hooks(
            functools.partial(self._emit, active), functools.partial(self._checkpoint, active)
        )
        # Checked first, so that a run that crashes its worker whatever it holds still ends.
        if attempts > self._settings.ORCH_MAX_ATTEMPTS:
            await self._fail(
                active, hooks, f"no worker finished the run in {attempts - 1} attempts"
            )
            return
        try:
            request = RunRequest.model_validate_json(reply[3])
            state = _state(request, reply[4])
        except ValidationError:
            await self._fail(active, hooks, "the run's request or checkpoint can't be read")
            return
        if not reply[4]:
            state.queue_s = max(0.0, (now_ms - int(reply[5])) / 1000)
            metrics.QUEUE_WAIT.observe(state.queue_s)
        if reply[6]:
            active.cancel.set()
        await hooks.event(
            "run.started",
            {"attempt": attempts, "worker": self.name, "turn": len(state.trajectory)},
        )
        if attempts > 1:
            metrics.RECLAIMED.inc()
        images = [await self._images.get(sha) for sha in request.images]
        inputs = [data for data in images if data is not None]
        if len(inputs) < len(images):
            error = "an input image is no longer in the image store (expired or deleted)"
            await hooks.event("error", {"status": "failed", "message": error})
            result = result_of(state, "failed", error=error)
        else:
            result = await self._engine.resume(state, inputs, hooks=hooks, cancel=active.cancel)
        await self._finish(active, state, result)

    async def _fail(self, active: _Active, hooks: "_Hooks", error: str) -> None:
        """End a run that can't be run at all (no usable state), saying why."""
        await hooks.event("error", {"status": "failed", "message": error})
        metrics.RUNS.labels("failed").inc()
        await self._finish(active, None, RunResult.empty("failed", error))

    async def _finish(self, active: _Active, state: RunState | None, result: RunResult) -> None:
        ttl = self._settings.ORCH_RUN_TTL_S
        summary = result.model_dump(mode="json", exclude={"trajectory"})
        done = await self._scripts.finish(
            keys=[run_key(active.run_id), STREAM, events_key(active.run_id)],
            args=[
                self.name,
                GROUP,
                result.status,
                result.model_dump_json(),
                dumps(summary),
                ttl,
                EVENTS_MAXLEN,
                state.model_dump_json() if state is not None else "",
            ],
        )
        if not done:
            active.lost = True
            raise RunAbandoned("another worker took the run over")

    async def _emit(self, active: _Active, kind: EventType, data: dict[str, Any]) -> None:
        try:
            added = await self._scripts.emit(
                keys=[run_key(active.run_id), events_key(active.run_id)],
                args=[self.name, kind, dumps(data), self._settings.ORCH_RUN_TTL_S, EVENTS_MAXLEN],
            )
        except RedisError as exc:  # the run can't be followed: leave it for another attempt
            raise RunAbandoned(f"Redis failed ({type(exc).__name__})") from exc
        if added == -1:
            active.lost = True
            raise RunAbandoned("another worker took the run over")

    async def _checkpoint(self, active: _Active, state: RunState) -> None:
        body = state.model_dump_json()
        metrics.CHECKPOINT_BYTES.observe(len(body))
        try:
            answer = await self._scripts.checkpoint(
                keys=[run_key(active.run_id)],
                args=[self.name, body, len(state.trajectory), self._settings.ORCH_RUN_TTL_S],
            )
        except RedisError as exc:
            raise RunAbandoned(f"Redis failed ({type(exc).__name__})") from exc
        if answer == -1:
            active.lost = True
            raise RunAbandoned("another worker took the run over")
        if answer == 1:
            active.cancel.set()

    async def _drop(self, entry: str) -> None:
        async with self._redis.pipeline(transaction=True) as pipe:
            pipe.xack(STREAM, GROUP, entry)
            pipe.xdel(STREAM, entry)
            await pipe.execute()

    async def _hand_back(self, entry: str) -> None:
        """An entry this worker won't run: marked idle, so the next reclaim anywhere takes it."""
        idle_ms = int(self._settings.ORCH_VISIBILITY_TIMEOUT_S * 1000) + 1
        await self._redis.xclaim(STREAM, GROUP, self.name, 0, [entry], idle=idle_ms, justid=True)

    async def _release(self, active: _Active) -> None:
        if not active.started:
            return  # not ours yet: its entry is still pending and will be reclaimed
        idle_ms = int(self._settings.ORCH_VISIBILITY_TIMEOUT_S * 1000) + 1
        with contextlib.suppress(RedisError):
            await self._scripts.release(
                keys=[run_key(active.run_id), STREAM],
                args=[self.name, GROUP, active.entry, idle_ms],
            )
            log.info("run %s handed back for another worker", active.run_id)

    async def _tend(self) -> None:
        while True:
            try:
                await self._renew()
                await self._reclaim()
                await self._publish()
                self._last_tick = time.monotonic()
            except ResponseError as exc:
                if "NOGROUP" in str(exc):
                    await ensure_group(self._redis)
                else:
                    log.warning("tending runs failed: %s", exc)
            except RedisError as exc:
                log.warning("tending runs failed (%s); retrying", type(exc).__name__)
            except Exception:  # a bug must not stop renewals for good
                log.exception("tending runs failed; retrying")
            await asyncio.sleep(self._settings.ORCH_HEARTBEAT_S)

    async def _renew(self) -> None:
        held = [a for a in self._active.values() if a.started and not a.lost]
        if not held:
            return
        async with self._redis.pipeline(transaction=False) as pipe:
            for a in held:
                await self._scripts.heartbeat(
                    keys=[run_key(a.run_id), STREAM], args=[self.name, GROUP, a.entry], client=pipe
                )
            answers = await pipe.execute()
        for a, answer in zip(held, answers, strict=True):
            if answer == -1 and a.task is not None:
                a.lost = True
                a.task.cancel()
            elif answer == 1:
                a.cancel.set()

    async def _reclaim(self) -> None:
        free = self._settings.ORCH_CONCURRENCY - len(self._active)
        if free <= 0 or self._stopping.is_set():
            return
        idle_ms = int(self._settings.ORCH_VISIBILITY_TIMEOUT_S * 1000)
        cursor, claimed, *_ = await self._redis.xautoclaim(
            STREAM, GROUP, self.name, idle_ms, start_id=self._cursor, count=free
        )
        self._cursor = cursor.decode() if isinstance(cursor, bytes) else str(cursor)
        for entry, fields in claimed:
            if not fields:
                await self._drop(entry.decode() if isinstance(entry, bytes) else entry)
                continue
            log.info("reclaiming run %s", fields.get(b"run", b"?").decode(errors="replace"))
            await self._spawn(entry, fields)

    async def _publish(self) -> None:
        now_ms = await redis_now_ms(self._redis)
        expires = now_ms + int(self._settings.ORCH_VISIBILITY_TIMEOUT_S * 1000)
        async with self._redis.pipeline(transaction=False) as pipe:
            pipe.zadd(WORKERS, {self.name: expires})
            pipe.zremrangebyscore(WORKERS, "-inf", now_ms)
            pipe.xinfo_groups(STREAM)
            *_, groups = await pipe.execute()
        for group in groups:
            if group.get("name") in (GROUP, GROUP.encode()):
                metrics.BACKLOG.set(group.get("lag") or 0)
                metrics.PENDING.set(group.get("pending") or 0)

    @staticmethod
    async def _wait(event: asyncio.Event, timeout_s: float) -> None:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(event.wait(), timeout_s)


@dataclass
class _Hooks(RunHooks):
    emit: Callable[[EventType, dict[str, Any]], Awaitable[None]]
    save: Callable[[RunState], Awaitable[None]]

    async def event(self, kind: EventType, data: dict[str, Any]) -> None:
        await self.emit(kind, data)

    async def checkpoint(self, state: RunState) -> None:
        await self.save(state)


def _state(request: RunRequest, checkpoint: bytes) -> RunState:
    if checkpoint:
        return RunState.model_validate_json(checkpoint)
    return RunState(question=request.question, images=request.images, options=request.options)


def _carrier(trace: bytes) -> dict[str, str]:
    try:
        carrier = json.loads(trace)
    except ValueError:
        return {}
    return {str(k): str(v) for k, v in carrier.items()} if isinstance(carrier, dict) else {}
