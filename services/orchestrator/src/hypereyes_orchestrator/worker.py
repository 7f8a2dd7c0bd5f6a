"""The durable worker: runs from the `hx:{runs}` stream, checkpointed, renewed, reclaimed.

A worker reads new entries through the consumer group (never more than
`ORCH_CONCURRENCY` runs at once) and, every `ORCH_HEARTBEAT_S`:

- renews the claim of each run it holds, and reads its cancellation flag;
- takes over entries no worker renewed for `ORCH_VISIBILITY_TIMEOUT_S` (a dead worker's)
  and resumes them from their last checkpoint: the interrupted turn runs again, no
  earlier one does. A take-over is a strike against the run until it next finishes a
  turn, and undone when the worker it was taken from turns out alive (paused); a run on
  its last strike is tried alone (this worker takes nothing else until it is), so that a
  run that takes its worker down fails by itself, not the runs resumed beside it;
- stops any run another worker took over from it (it had stalled past the timeout);
- publishes the queue's backlog and its own liveness (`hx:{runs}:workers`).

On shutdown it stops reading, lets running runs finish for `ORCH_DRAIN_TIMEOUT_S`, then
hands the rest back so another worker resumes them at once.
"""

import asyncio
import contextlib
import enum
import functools
import logging
import os
import secrets
import socket
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

from opentelemetry import context as otel_context
from opentelemetry import propagate
from pydantic import ValidationError
from redis.exceptions import RedisError, ResponseError

from hypereyes.images import release_memory
from hypereyes.imagestore import ImageStore
from hypereyes.redis_client import RedisClient
from hypereyes_api import events
from hypereyes_api.runs import RunResult
from hypereyes_orchestrator import metrics
from hypereyes_orchestrator.engine import Engine, RunAbandoned, RunHooks, result_of
from hypereyes_orchestrator.settings import OrchestratorSettings
from hypereyes_orchestrator.state import RunState
from hypereyes_orchestrator.store import STREAM, Delivery, RunStore, Started

log = logging.getLogger(__name__)


class Phase(enum.Enum):
    """Where a run this worker holds is. Every run starts `DELIVERED`; then

    - `DELIVERED → WAITING_ALONE`: taken over on its last strike, it waits (its entry kept
      each tick, so no other worker reclaims it) until it can run alone;
    - `DELIVERED | WAITING_ALONE → RUNNING`: started: owned in Redis, renewed each tick;
    - `→ ENDING`: being finished, or handed back: no longer renewed, and its loss no longer
      a take-over;
    - `→ LOST`: another worker owns it now (a renewal, a write or the finish found so):
      stopped here at once, its strike refunded if this worker was alive all along."""

    DELIVERED = enum.auto()
    WAITING_ALONE = enum.auto()
    RUNNING = enum.auto()
    ENDING = enum.auto()
    LOST = enum.auto()


@dataclass
class _Active:
    run_id: str
    entry: str
    reclaimed: bool = False
    """Taken from a worker that stopped renewing it: perhaps on its last strike."""
    phase: Phase = Phase.DELIVERED
    task: asyncio.Task[None] | None = None
    cancel: asyncio.Event = field(default_factory=asyncio.Event)


class Worker:
    def __init__(self, settings: OrchestratorSettings, redis: RedisClient, engine: Engine) -> None:
        self.name = settings.ORCH_WORKER_NAME or (
            f"{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(3)}"
        )
        self._settings = settings
        self._store = RunStore(redis, ttl_s=settings.ORCH_RUN_TTL_S)
        self._engine = engine
        self._images = ImageStore(redis, ttl_s=settings.ORCH_RUN_TTL_S)
        self._active: dict[str, _Active] = {}
        self._freed = asyncio.Event()
        self._changed = asyncio.Condition()
        """Notified as a run ends or starts to wait to run alone: the waiting look again."""
        self._running_alone: _Active | None = None
        self._left: dict[str, str] = {}
        """Runs stopped here when Redis failed under them (run id → entry): handed back, or
        their take-over refunded, once Redis answers again."""
        self._stopping = asyncio.Event()
        self._last_tick = 0.0
        self._cursor = "0-0"
        self._tending: asyncio.Task[None] | None = None
        self._idle_ms = int(settings.ORCH_VISIBILITY_TIMEOUT_S * 1000)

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
            await self._hand_back_left()
            await self._store.leave(self.name)

    def _taking(self) -> int:
        """How many more runs this worker takes: none while a run waits to run alone, or
        runs alone."""
        phases = (a.phase for a in self._active.values())
        if self._running_alone is not None or Phase.WAITING_ALONE in phases:
            return 0
        return self._settings.ORCH_CONCURRENCY - len(self._active)

    async def _consume(self) -> None:
        while not self._stopping.is_set():
            free = self._taking()
            if free <= 0:
                self._freed.clear()
                await self._wait(self._freed, 1.0)
                continue
            try:
                for delivery in await self._store.deliveries(self.name, free, block_ms=1000):
                    await self._spawn(delivery)
            except RedisError as exc:
                log.warning("reading %s failed (%s); retrying", STREAM, exc)
                await self._wait(self._stopping, 1.0)
            except Exception:  # a bug must not stop the consumer for good
                log.exception("consuming %s failed; retrying", STREAM)
                await self._wait(self._stopping, 1.0)

    async def _spawn(self, delivery: Delivery, *, reclaimed: bool = False) -> None:
        run_id = delivery.run_id
        if run_id is None:
            log.warning("dropping stream entry %s: no valid run id", delivery.entry)
            await self._store.drop(delivery.entry)
            return
        if run_id in self._active:
            return
        if self._stopping.is_set() or len(self._active) >= self._settings.ORCH_CONCURRENCY:
            # Read or reclaimed just as we filled up or left: the next reclaim anywhere takes it.
            await self._store.hand_back(self.name, delivery.entry, idle_ms=self._idle_ms + 1)
            return
        active = _Active(run_id, delivery.entry, reclaimed=reclaimed)
        self._active[run_id] = active
        active.task = asyncio.create_task(self._execute(active, delivery.trace))

    async def _execute(self, active: _Active, carrier: dict[str, str]) -> None:
        token = otel_context.attach(propagate.extract(carrier))
        try:
            await self._run(active)
        except RunAbandoned as exc:
            if active.phase is Phase.LOST:
                await self._abandon(active)
            else:  # Redis failed under it
                self._left[active.run_id] = active.entry
            log.warning("run %s stopped here, left for another attempt: %s", active.run_id, exc)
        except RedisError as exc:
            self._left[active.run_id] = active.entry
            log.warning("run %s: Redis failed (%s); left for another attempt", active.run_id, exc)
        except Exception:  # a bug: handed back at once, a strike (ORCH_MAX_ATTEMPTS) on the run
            log.exception(
                "run %s failed in its worker task; left for another attempt", active.run_id
            )
            await self._release(active, failed=True)
        except asyncio.CancelledError:
            if active.phase is not Phase.LOST:  # shutting down: hand it over, then cancel
                await self._release(active)
                raise
            await self._abandon(active)
            log.warning("run %s was taken over by another worker; stopped here", active.run_id)
        finally:
            otel_context.detach(token)
            self._active.pop(active.run_id, None)
            if self._running_alone is active:
                self._running_alone = None
            self._freed.set()
            async with self._changed:
                self._changed.notify_all()
            # The run's images are garbage now; their memory goes back to the system (in a
            # thread: trimming a large heap takes milliseconds).
            with contextlib.suppress(RuntimeError):  # the executor is gone: shutting down
                asyncio.get_running_loop().run_in_executor(None, release_memory)

    async def _abandon(self, active: _Active) -> None:
        """The run was taken from this worker, alive: not the run's fault, nor a crash."""
        metrics.ABANDONED.inc()
        with contextlib.suppress(RedisError):
            if await self._store.refund(active.run_id, self.name):
                metrics.REFUNDED.inc()

    async def _alone(self, active: _Active) -> None:
        """Hold a run on its last strike (its entry kept, not started) until it is this
        worker's only started run and the first of those waiting: a run that takes its
        worker down then fails alone; the runs resumed with it go on."""
        strikes = await self._store.strikes_if_taken_over(active.run_id, self.name)
        if strikes is None or strikes + 1 != self._settings.ORCH_MAX_ATTEMPTS - 1:
            return
        metrics.RUNS_ALONE.inc()
        log.info("run %s is on its last strike: it waits to run alone", active.run_id)

        def turn() -> bool:
            if self._running_alone is not None:
                return False
            phases = [a.phase for a in self._active.values()]
            first = next(a for a in self._active.values() if a.phase is Phase.WAITING_ALONE)
            return first is active and all(p is Phase.WAITING_ALONE for p in phases)

        async with self._changed:
            active.phase = Phase.WAITING_ALONE
            self._changed.notify_all()
            await self._changed.wait_for(turn)
            self._running_alone = active
        log.info("run %s runs alone", active.run_id)

    async def _run(self, active: _Active) -> None:
        if active.reclaimed:
            await self._alone(active)
        started = await self._store.start(active.run_id, self.name, active.entry)
        if started is None:  # finished (say, cancelled while queued), expired, or queued twice
            await self._store.drop(active.entry)
            return
        active.phase = Phase.RUNNING
        if started.taken_over:
            metrics.RECLAIMED.inc()
        hooks = _Hooks(
            functools.partial(self._emit, active), functools.partial(self._checkpoint, active)
        )
        try:
            request, state = started.read()
        except ValidationError:
            await self._fail(active, hooks, "the run's request or checkpoint can't be read")
            return
        _count_queued(started, state)
        # Before anything of the run is run again (its images, its turn): a run that crashes
        # its worker whatever it holds still ends, with what it did up to its checkpoint.
        error = self._given_up(started)
        if error is not None:
            await self._fail(active, hooks, error, state)
            return
        await self._begin(active, hooks, started, state)
        images = [await self._images.get(sha) for sha in request.images]
        inputs = [data for data in images if data is not None]
        if len(inputs) < len(images):
            error = "an input image is no longer in the image store (expired or deleted)"
            await hooks.event(events.RunError(status="failed", message=error))
            result = result_of(state, "failed", error=error)
        else:
            result = await self._engine.resume(state, inputs, hooks=hooks, cancel=active.cancel)
        await self._finish(active, state, result)

    async def _begin(
        self, active: _Active, hooks: "_Hooks", started: Started, state: RunState
    ) -> None:
        if started.cancel_requested:
            active.cancel.set()
        turn = len(state.trajectory)
        await hooks.event(events.RunStarted(attempt=started.attempts, worker=self.name, turn=turn))

    def _given_up(self, started: Started) -> str | None:
        """Why a run is not tried again: it took down (or failed) every worker that tried
        one of its turns, ORCH_MAX_ATTEMPTS times in a row."""
        if started.strikes < self._settings.ORCH_MAX_ATTEMPTS:
            return None
        return (
            f"no worker finished the run in {started.strikes} attempts (each time its worker "
            "stopped, or failed in its task for it, before the turn it was on was done)"
        )

    async def _fail(
        self, active: _Active, hooks: "_Hooks", error: str, state: RunState | None = None
    ) -> None:
        """End a run that is not run again, saying why: with its turns up to its checkpoint
        (`state`), or none when it has no usable state."""
        await hooks.event(events.RunError(status="failed", message=error))
        if state is None:
            metrics.RUNS.labels("failed").inc()
            result = RunResult.empty("failed", error)
        else:
            result = result_of(state, "failed", error=error)
        await self._finish(active, state, result)

    async def _finish(self, active: _Active, state: RunState | None, result: RunResult) -> None:
        if active.phase is Phase.LOST:  # a renewal found it taken over: its finish is fenced
            raise RunAbandoned("another worker took the run over")
        active.phase = Phase.ENDING
        if not await self._store.finish(active.run_id, self.name, active.entry, result, state):
            active.phase = Phase.LOST
            metrics.FENCED.labels("finish").inc()
            raise RunAbandoned("another worker took the run over")

    async def _emit(self, active: _Active, event: events.Event) -> None:
        try:
            added = await self._store.emit(active.run_id, self.name, event)
        except RedisError as exc:  # the run can't be followed: leave it for another attempt
            raise RunAbandoned(f"Redis failed ({type(exc).__name__})") from exc
        if added is None:
            active.phase = Phase.LOST
            metrics.FENCED.labels("event").inc()
            raise RunAbandoned("another worker took the run over")

    async def _checkpoint(self, active: _Active, state: RunState) -> None:
        body = state.model_dump_json()
        metrics.CHECKPOINT_BYTES.observe(len(body))
        try:
            claim = await self._store.checkpoint(
                active.run_id, self.name, body, turns=len(state.trajectory)
            )
        except RedisError as exc:
            raise RunAbandoned(f"Redis failed ({type(exc).__name__})") from exc
        if claim == "lost":
            active.phase = Phase.LOST
            metrics.FENCED.labels("checkpoint").inc()
            raise RunAbandoned("another worker took the run over")
        if claim == "cancel":
            active.cancel.set()

    async def _release(self, active: _Active, *, failed: bool = False) -> None:
        started = active.phase not in (Phase.DELIVERED, Phase.WAITING_ALONE)
        active.phase = Phase.ENDING
        if not started:  # not started here: its entry, marked idle, goes to the next reclaim
            with contextlib.suppress(RedisError):
                await self._store.hand_back(self.name, active.entry, idle_ms=self._idle_ms + 1)
            return
        with contextlib.suppress(RedisError):
            await self._store.release(
                active.run_id,
                self.name,
                active.entry,
                idle_ms=self._idle_ms + 1,
                why="failed" if failed else "shutdown",
            )
            log.info("run %s handed back for another worker", active.run_id)

    async def _tend(self) -> None:
        while True:
            try:
                await self._renew()
                await self._reclaim()
                await self._publish()
                self._last_tick = time.monotonic()
                await self._hand_back_left()
                await self._settle_submits()
            except ResponseError as exc:
                if "NOGROUP" in str(exc):
                    await self._store.ensure_group()
                else:
                    log.warning("tending runs failed: %s", exc)
            except RedisError as exc:
                log.warning("tending runs failed (%s); retrying", type(exc).__name__)
            except Exception:  # a bug must not stop renewals for good
                log.exception("tending runs failed; retrying")
            await asyncio.sleep(self._settings.ORCH_HEARTBEAT_S)

    async def _hand_back_left(self) -> None:
        """Runs left when Redis failed: this worker was alive, so no strike stands against
        them. One still its own is handed back (resumed at once, here or elsewhere); one
        taken over meanwhile (by another worker, or by this one since) has that take-over
        refunded. One whose shard still fails is tried at the next tick."""
        for run_id, entry in list(self._left.items()):
            try:
                await self._settle_left(run_id, entry)
            except RedisError as exc:
                log.warning("handing back run %s failed (%s); retrying", run_id, exc)
                continue
            del self._left[run_id]

    async def _settle_left(self, run_id: str, entry: str) -> None:
        resumed = run_id in self._active  # taken back by this worker since
        idle_ms = self._idle_ms + 1
        if not resumed and await self._store.release(
            run_id, self.name, entry, idle_ms=idle_ms, why="cut_off"
        ):
            return
        if await self._store.refund(run_id, self.name):
            metrics.REFUNDED.inc()
        if not resumed:  # not started again before it stopped: goes on at once
            await self._store.hand_back(self.name, entry, idle_ms=idle_ms)

    async def _renew(self) -> None:
        waiting = [a for a in self._active.values() if a.phase is Phase.WAITING_ALONE]
        kept = await self._store.keep(self.name, [a.entry for a in waiting])
        for a in waiting:
            if a.entry not in kept and a.task is not None:  # reclaimed while this worker stalled
                a.phase = Phase.LOST
                a.task.cancel()
        held = [a for a in self._active.values() if a.phase is Phase.RUNNING]
        if not held:
            return
        claims = await self._store.renew(self.name, [(a.run_id, a.entry) for a in held])
        for a, claim in zip(held, claims, strict=True):
            if a.phase is not Phase.RUNNING:  # ended or lost while this renewal was under way
                continue
            if claim == "lost" and a.task is not None:
                a.phase = Phase.LOST
                metrics.FENCED.labels("renew").inc()
                a.task.cancel()
            elif claim == "cancel":
                a.cancel.set()

    async def _reclaim(self) -> None:
        free = self._taking()
        if free <= 0 or self._stopping.is_set():
            return
        self._cursor, claimed = await self._store.reclaim(
            self.name, idle_ms=self._idle_ms, count=free, cursor=self._cursor
        )
        for delivery in claimed:
            if delivery.run_id is not None:
                log.info("reclaiming run %s", delivery.run_id)
            await self._spawn(delivery, reclaimed=True)

    async def _publish(self) -> None:
        lag, pending = await self._store.publish(self.name, alive_ms=self._idle_ms)
        metrics.BACKLOG.set(lag)
        metrics.PENDING.set(pending)

    async def _settle_submits(self) -> None:
        settled = await self._store.settle_submits()
        if settled:
            metrics.SUBMITS_SETTLED.inc(settled)
            log.warning("ended %d runs that interrupted submits left unqueued", settled)

    @staticmethod
    async def _wait(event: asyncio.Event, timeout_s: float) -> None:
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout_s):  # not wait_for: it can swallow a cancel
                await event.wait()


def _count_queued(started: Started, state: RunState) -> None:
    """A run's time queued: until a worker first started it, whatever came after (a start
    from a checkpoint has it already)."""
    if started.checkpoint_json is not None:
        return
    state.queue_s = max(0.0, (started.first_started_ms - started.created_ms) / 1000)
    if started.first_started_ms == started.now_ms:  # this is that first start
        metrics.QUEUE_WAIT.observe(state.queue_s)


@dataclass
class _Hooks(RunHooks):
    emit: Callable[[events.Event], Awaitable[None]]
    save: Callable[[RunState], Awaitable[None]]

    async def event(self, event: events.Event) -> None:
        await self.emit(event)

    async def checkpoint(self, state: RunState) -> None:
        await self.save(state)
