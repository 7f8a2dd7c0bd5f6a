"""The orchestrator's client: submit a run, follow its events, read its state, cancel it.

It speaks to Redis, where the workers are, so any number of callers (the gateway's
replicas) and workers share one queue. It is the only way in: callers never touch the
keys themselves.

    client = OrchestratorClient(redis)
    run_id = await client.submit("Who is this?", [jpeg_bytes])
    async for event in client.events(run_id):
        print(event.type, event.data)  # a typed event (`hypereyes_api.events`)
    info = await client.get(run_id)  # info.result.answer
"""

import uuid
from collections.abc import AsyncIterator, Sequence

from opentelemetry import propagate

from hypereyes.imagestore import ImageStore
from hypereyes.redis_client import RedisClient
from hypereyes_api.events import RunEvent, is_event_id
from hypereyes_api.runs import RunInfo, RunOptions, RunRequest, RunResult
from hypereyes_orchestrator.follow import EventHub, TooSlow
from hypereyes_orchestrator.images import ImageNotFound, ImagesBusy, Recutter, RunImage, run_image
from hypereyes_orchestrator.store import (
    RUN_ID,
    RUN_TTL_S,
    Backlog,
    Cancelled,
    Ended,
    RunNotFound,
    RunStore,
)

__all__ = [
    "Backlog",
    "Cancelled",
    "Ended",
    "ImageNotFound",
    "ImagesBusy",
    "OrchestratorClient",
    "RunImage",
    "RunNotFound",
    "TooSlow",
]


class OrchestratorClient:
    def __init__(self, redis: RedisClient, *, ttl_s: int = RUN_TTL_S) -> None:
        """`ttl_s`: how long a run, its events and its images are kept (`ORCH_RUN_TTL_S`)."""
        self._store = RunStore(redis, ttl_s=ttl_s)
        self._images = ImageStore(redis, ttl_s=ttl_s)
        self._hub = EventHub(self._store)
        self._recutter = Recutter()

    async def aclose(self) -> None:
        """Stop following (the event reader gives its connection back); the Redis client
        is the caller's to close."""
        await self._hub.aclose()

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
        await self._store.submit(run_id, request, carrier)
        return run_id

    async def get(self, run_id: str) -> RunInfo:
        return await self._store.info(run_id)

    async def events(self, run_id: str, after: str = "0-0") -> AsyncIterator[RunEvent]:
        """The run's events after the event id `after` (all of them by default), as they
        come, until `run.finished`; at once nothing more for a finished run whose
        `run.finished` is at or before `after`. Every caller in this process shares one
        reader and its one connection (`follow`). Raises RunNotFound for a run that
        doesn't exist, and `TooSlow` when the caller fell a buffer behind (resume from the
        last id taken)."""
        if not is_event_id(after):
            raise ValueError("`after` is an event id such as 1765700000000-0")
        async for event in self._hub.follow(run_id, after):
            yield event

    async def wait(self, run_id: str) -> RunResult:
        """Follow the run to its end and return its result (wrap it in a timeout)."""
        async for _ in self.events(run_id):
            pass
        info = await self.get(run_id)
        if info.result is None:  # finished runs always hold one; an expired run doesn't
            raise RunNotFound(run_id)
        return info.result

    async def image(self, run: RunInfo, image_id: str, *, tenant: str = "") -> RunImage:
        """One of the run's images (`img_N`; `run` as `get` read it): an input as stored,
        or a crop as a PNG, cut
        again from its box (a few at a time, shared fairly between `tenant`s, an opaque
        name: the gateway's API key; the newest kept). Raises RunNotFound, ImageNotFound
        (with why), or ImagesBusy (retry). Cancelled while it waits, it leaves the queue."""
        return await run_image(
            self._store, self._images, self._recutter, run, image_id, tenant=tenant
        )

    async def cancel(self, run_id: str) -> RunInfo:
        """Cancel a run: a queued one ends now, a running one within a heartbeat (its
        worker stops it between or during steps); a finished one is left as it is."""
        if await self._store.cancel(run_id) == "missing":
            raise RunNotFound(run_id)
        return await self.get(run_id)

    async def finished(self, run_ids: Sequence[str]) -> set[str]:
        """Which of these runs have ended, or no longer exist (expired)."""
        return await self._store.finished(run_ids)

    async def ended(self, run_ids: Sequence[str]) -> Ended:
        """Which of these runs have ended, and which have no record (expired, or a submit
        that has not stored it yet): what freeing a run's slot needs to tell apart."""
        return await self._store.ended(run_ids)

    async def workers(self) -> list[str]:
        """The workers that renewed their runs within the visibility timeout."""
        return await self._store.workers()

    async def backlog(self) -> Backlog:
        """The queue's depth and pace, for admission control and autoscaling."""
        return await self._store.backlog()

    async def admission(self) -> tuple[int, Backlog]:
        """The workers alive and the backlog, in one round trip: what admitting a run needs."""
        return await self._store.admission()
