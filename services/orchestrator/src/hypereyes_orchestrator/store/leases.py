"""The workers' half of the store: a run delivered, started (a lease on it), renewed,
checkpointed, its events appended, and finished or handed back. Every write that depends
on who owns a run checks `owner` inside its script."""

from collections.abc import Sequence
from typing import Any

from redis.exceptions import ResponseError

from hypereyes_api.events import Event
from hypereyes_api.runs import RunResult
from hypereyes_orchestrator.state import RunState
from hypereyes_orchestrator.store.base import StoreBase
from hypereyes_orchestrator.store.codec import claim_of, delivery_of, finished_event, text_of
from hypereyes_orchestrator.store.keys import (
    EVENTS_MAXLEN,
    GROUP,
    STREAM,
    WORKERS,
    events_key,
    run_key,
)
from hypereyes_orchestrator.store.replies import Claim, Delivery, Release, Started


class Leases(StoreBase):
    """Runs as the workers hold them."""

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
        entries = [entry for _, batch in reply or [] for entry in batch]
        return [delivery_of(entry, fields) for entry, fields in entries]

    async def reclaim(
        self, worker: str, *, idle_ms: int, count: int, cursor: str
    ) -> tuple[str, list[Delivery]]:
        """Entries no worker renewed for `idle_ms`, now `worker`'s; and the scan's next
        cursor. An entry deleted meanwhile comes back with no run (to be dropped)."""
        next_cursor, claimed, *_ = await self.redis.xautoclaim(
            STREAM, GROUP, worker, idle_ms, start_id=cursor, count=count
        )
        return text_of(next_cursor), [delivery_of(entry, fields) for entry, fields in claimed]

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
        return claim_of(answer)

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
                finished_event(result),
                self.ttl_s,
                EVENTS_MAXLEN,
                state.model_dump_json() if state is not None else "",
            ],
        )
        if int(done[0]) != 1:
            return False
        await self.drop(entry, ended_ms=int(done[1]))
        return True

    async def hand_back(self, worker: str, entry: str, *, idle_ms: int) -> None:
        """An entry `worker` won't run: marked idle, so the next reclaim anywhere takes it
        (unless another worker reclaimed it already)."""
        await self._set_idle(worker, [entry], idle_ms=idle_ms)

    async def _set_idle(self, worker: str, entries: Sequence[str], *, idle_ms: int) -> set[str]:
        if not entries:
            return set()
        kept = await self._keep(keys=[STREAM], args=[worker, GROUP, idle_ms, *entries])
        return {text_of(entry) for entry in kept}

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
