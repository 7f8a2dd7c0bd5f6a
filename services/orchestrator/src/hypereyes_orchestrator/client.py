"""The orchestrator's client: submit a run, follow its events, read its state, cancel it.

It speaks to Redis, where the workers are, so any number of callers (the gateway's
replicas) and workers share one queue. It is the only way in: callers never touch the
keys themselves.

    client = OrchestratorClient(redis)
    run_id = await client.submit("Who is this?", [jpeg_bytes])
    async for event in client.events(run_id):
        print(event.type, event.data)
    info = await client.get(run_id)  # info.result.answer
"""

import json
import re
import uuid
from collections.abc import AsyncIterator, Sequence
from typing import Any

from opentelemetry import propagate
from pydantic import BaseModel, ValidationError
from redis.asyncio import Redis

from hypereyes.imagestore import ImageStore
from hypereyes_orchestrator.api import (
    FINAL_STATUSES,
    RunEvent,
    RunInfo,
    RunOptions,
    RunRequest,
    RunResult,
)
from hypereyes_orchestrator.store import (
    EVENTS_MAXLEN,
    GROUP,
    RUN_ID,
    STREAM,
    WORKERS,
    Scripts,
    dumps,
    events_key,
    redis_now_ms,
    run_key,
)

DEFAULT_TTL_S = 86_400
_EVENT_ID = re.compile(r"^\d{1,20}(-\d{1,20})?$")
_FIELDS = ("request", "status", "attempts", "turns", "created_ms", "started_ms", "finished_ms")


class RunNotFound(LookupError):
    """No such run (never submitted, or expired)."""


class Backlog(BaseModel):
    waiting: int
    """Submitted, not yet delivered to a worker."""
    running: int
    """Delivered to a worker, not finished."""


class OrchestratorClient:
    def __init__(self, redis: "Redis", *, ttl_s: int = DEFAULT_TTL_S) -> None:
        """`ttl_s`: how long a run, its events and its images are kept (`ORCH_RUN_TTL_S`)."""
        self._redis = redis
        self._ttl_s = ttl_s
        self._scripts = Scripts.register(redis)
        self._images = ImageStore(redis, ttl_s=ttl_s)

    async def submit(
        self,
        question: str,
        images: Sequence[bytes] = (),
        options: RunOptions | None = None,
        *,
        run_id: str | None = None,
        metadata: dict[str, str] | None = None,
    ) -> str:
        """Queue a run and return its id. Submitting an id that exists queues nothing more
        (a retried submit is safe); the images' bytes are stored by sha256 first."""
        run_id = run_id or f"run_{uuid.uuid4().hex}"
        if not RUN_ID.match(run_id):
            raise ValueError("a run id is 1-100 letters, digits and _ . : -")
        shas = [await self._images.put(data) for data in images]
        request = RunRequest(
            question=question,
            images=shas,
            options=options or RunOptions(),
            metadata=metadata or {},
        )
        carrier: dict[str, str] = {}
        propagate.inject(carrier)  # the worker's spans join the submitter's trace
        await self._scripts.submit(
            keys=[run_key(run_id), STREAM],
            args=[run_id, request.model_dump_json(), dumps(carrier), self._ttl_s],
        )
        return run_id

    async def get(self, run_id: str) -> RunInfo:
        key = run_key(run_id)
        async with self._redis.pipeline(transaction=True) as pipe:
            pipe.hmget(key, _FIELDS)
            pipe.hexists(key, "cancel")
            pipe.hget(key, "result")
            fields, cancel, result = await pipe.execute()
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

    async def events(
        self, run_id: str, after: str = "0-0", *, poll_ms: int = 1000
    ) -> AsyncIterator[RunEvent]:
        """The run's events after the event id `after` (all of them by default), as they
        come, until `run.finished`. Raises RunNotFound for a run that doesn't exist."""
        if not _EVENT_ID.match(after):
            raise ValueError("`after` is an event id such as 1765700000000-0")
        key = events_key(run_id)
        while True:
            reply: Any = await self._redis.xread({key: after}, count=100, block=poll_ms)
            if not reply:
                if not await self._redis.exists(run_key(run_id)):
                    raise RunNotFound(run_id)
                continue
            for entry, fields in reply[0][1]:
                after = entry.decode()
                event = _event(after, fields)
                if event is None:
                    continue
                yield event
                if event.type == "run.finished":
                    return

    async def wait(self, run_id: str) -> RunResult:
        """Follow the run to its end and return its result (wrap it in a timeout)."""
        async for _ in self.events(run_id):
            pass
        info = await self.get(run_id)
        if info.result is None:  # finished runs always hold one; an expired run doesn't
            raise RunNotFound(run_id)
        return info.result

    async def cancel(self, run_id: str) -> RunInfo:
        """Cancel a run: a queued one ends now, a running one within a heartbeat (its
        worker stops it between or during steps); a finished one is left as it is."""
        created, now_ms = await self._redis.hget(run_key(run_id), "created_ms"), 0
        if created is not None:
            now_ms = await redis_now_ms(self._redis)
        queue_s = max(0.0, (now_ms - int(created or 0)) / 1000)
        result = RunResult.empty(
            "cancelled", "cancelled before a worker started it", queue_s=queue_s
        )
        answer = await self._scripts.cancel(
            keys=[run_key(run_id), STREAM, events_key(run_id)],
            args=[
                GROUP,
                "cancelled",
                result.model_dump_json(),
                dumps(result.model_dump(mode="json", exclude={"trajectory"})),
                self._ttl_s,
                EVENTS_MAXLEN,
            ],
        )
        if answer == b"missing":
            raise RunNotFound(run_id)
        return await self.get(run_id)

    async def finished(self, run_ids: Sequence[str]) -> set[str]:
        """Which of these runs have ended, or no longer exist (expired)."""
        async with self._redis.pipeline(transaction=False) as pipe:
            for run_id in run_ids:
                pipe.hget(run_key(run_id), "status")
            statuses = await pipe.execute()
        return {
            run_id
            for run_id, status in zip(run_ids, statuses, strict=True)
            if status is None or status.decode() in FINAL_STATUSES
        }

    async def workers(self) -> list[str]:
        """The workers that renewed their runs within the visibility timeout."""
        now_ms = await redis_now_ms(self._redis)
        names: list[Any] = await self._redis.zrangebyscore(WORKERS, now_ms, "+inf")
        return [name.decode() for name in names]

    async def backlog(self) -> Backlog:
        """The queue's depth, for admission control and autoscaling."""
        async with self._redis.pipeline(transaction=False) as pipe:
            pipe.xlen(STREAM)
            pipe.xpending(STREAM, GROUP)
            length, pending = await pipe.execute(raise_on_error=False)
        running = int(pending["pending"]) if isinstance(pending, dict) else 0
        return Backlog(waiting=max(0, int(length) - running), running=running)


def _event(entry: str, fields: dict[bytes, bytes]) -> RunEvent | None:
    try:
        return RunEvent(id=entry, type=fields[b"type"].decode(), data=json.loads(fields[b"data"]))
    except (KeyError, ValueError, ValidationError):
        return None  # not one of ours: skipped rather than ending the reader


def _seconds(ms: bytes | None) -> float | None:
    return int(ms) / 1000 if ms else None
