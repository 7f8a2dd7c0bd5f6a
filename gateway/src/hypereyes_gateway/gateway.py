"""What the gateway does with a question, whichever API it came in by: check, admit,
queue, then follow the run.

The order is the contract: the size of what the request itself carries (its earlier
exchanges, its number of images: a request too large doesn't count against the key), then
the per-minute limit (cheap, protects the rest), then the inputs (question, session and
its context, images fetched and decoded), then admission (a worker is alive, the backlog
and the key's concurrent runs are within bounds), and only then is anything stored or
queued. A refusal at any step leaves nothing behind.
"""

import asyncio
import contextlib
import math
import time
import uuid
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, field

from redis.exceptions import RedisError

from hypereyes.images import content_hash, pixels
from hypereyes.imagestore import ImageStore
from hypereyes.protocol.prompts import follow_up, with_images
from hypereyes.redis_client import RedisClient
from hypereyes.stored import Taken
from hypereyes_api.events import RunEvent, RunFinished
from hypereyes_api.runs import RunInfo, RunOptions
from hypereyes_api.v1 import ImageInput
from hypereyes_gateway import metrics
from hypereyes_gateway.chain import Earlier, recorded
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.inputs import CheckedImage, Inputs
from hypereyes_gateway.limits import Decision, Limits
from hypereyes_gateway.recent import RecentRuns
from hypereyes_gateway.sessions import Session, Sessions
from hypereyes_gateway.settings import GatewaySettings
from hypereyes_orchestrator.client import (
    Backlog,
    ImageNotFound,
    ImagesBusy,
    OrchestratorClient,
    RunImage,
    RunNotFound,
)

ImageSource = ImageInput | tuple[str, bytes]
"""A JSON image, or an uploaded file's (name, bytes)."""
QUEUE_GRACE_S = 120
"""A run's deadline starts when a worker takes it: who waits for its end allows this much
more, for its time in the queue."""


@dataclass(frozen=True)
class Surface:
    """An API a question comes in by: its name (the run's `api`, its metrics' label), what
    its request calls the question, the images and what the question continues (each
    error's `param` names them so), and whether the gateway keeps a session for it."""

    name: str
    question_param: str = "question"
    image_param: str = "images"
    session_param: str = "session_id"
    keeps_session: bool = True


ASK = Surface("ask")
"""`/v1/ask`: a session kept by the gateway (`session_id`)."""
CHAT = Surface("chat", question_param="messages", image_param="image_url", keeps_session=False)
"""Chat completions: the context comes in the request's messages; no session is kept."""
RESPONSES = Surface(
    "responses",
    question_param="input",
    image_param="input_image",
    session_param="previous_response_id",
    keeps_session=False,
)
"""The Responses API: what a response continues is its chain (`Ask.earlier`)."""


@dataclass
class Ask:
    question: str
    images: Sequence[ImageSource] = ()
    options: RunOptions = field(default_factory=RunOptions)
    session_id: str | None = None
    history: Sequence[tuple[str, str]] = ()
    """Earlier exchanges the request itself carries (chat completions' messages)."""
    surface: Surface = ASK
    tags: dict[str, str] = field(default_factory=dict)
    """Kept with the run, for the API it came by (a response's `background`, say)."""
    earlier: Earlier | None = None
    """What the question continues when its API keeps that with the runs, not in a session
    (a response's chain, `chain.py`): the run is asked after it, and records its own."""


@dataclass(frozen=True)
class Submitted:
    """A queued run: its id, and its session's (None for chat completions, which keep none)."""

    run_id: str
    session_id: str | None


class Gateway:
    def __init__(
        self,
        settings: GatewaySettings,
        redis: RedisClient,
        runs: OrchestratorClient,
        inputs: Inputs,
    ) -> None:
        self._settings = settings
        self._runs = runs
        self._inputs = inputs
        self._images = ImageStore(redis, ttl_s=settings.ORCH_RUN_TTL_S)
        self._sessions = Sessions(redis, ttl_s=settings.GATEWAY_SESSION_TTL_S)
        self._recent = RecentRuns(redis, ttl_s=settings.ORCH_RUN_TTL_S)
        self._limits = Limits(
            redis,
            rpm=settings.GATEWAY_RATE_LIMIT_RPM,
            max_runs=settings.GATEWAY_MAX_CONCURRENT_RUNS,
            max_pixels=settings.GATEWAY_MAX_KEY_PIXELS,
            run_ttl_s=settings.ORCH_RUN_TTL_S,
            max_stored_bytes=settings.GATEWAY_MAX_KEY_STORED_MB * MB,
            image_reads_per_min=settings.GATEWAY_IMAGE_READS_PER_MIN,
        )

    async def submit(self, key_id: str, ask: Ask) -> Submitted:
        """Check, admit and queue `ask`."""
        self._may_record(ask.options)
        ask.options = _owned(ask.options, key_id)
        # What the request itself carries, bounded before it counts against the key.
        surface = ask.surface
        carried = self._inputs.context(ask.history, param=surface.question_param)
        self._inputs.count(len(ask.images), param=surface.image_param)
        _admit(await self._limits.request(key_id), "rate", "requests per minute")
        question = self._inputs.question(ask.question, param=surface.question_param)
        session = await self._session(key_id, ask.session_id, surface.session_param)
        await self._idle(session, surface.session_param)
        earlier = ask.earlier or Earlier(session.images, await self._earlier(session))
        self._inputs.count(len(earlier.images) + len(ask.images), param=surface.image_param)
        history = self._inputs.context([*earlier.exchanges, *carried], param=surface.session_param)
        stored = await self._stored(earlier.images, surface.session_param)
        # The run sees the session's images and the new ones: all within one pixel budget.
        stored_pixels = sum(pixels(data) or 0 for data in stored)
        checked = await self._images_of(
            ask, self._settings.GATEWAY_MAX_REQUEST_PIXELS - stored_pixels
        )
        new_images = [image.data for image in checked]
        images = stored + new_images
        # A session's question names its own images (`img_N`…) in the context of what
        # follows; the run asks it so too once the session had images before it.
        named = with_images(question, len(stored), len(new_images))
        asked = named if stored else question
        await self._admission(ask.options.timeout_s)
        run_id = f"run_{uuid.uuid4().hex}"
        run_pixels = stored_pixels + sum(image.pixels for image in checked)
        decision = await self._limits.start_run(key_id, run_id, run_pixels, self._runs.ended)
        _admit(decision, *_KEY_LIMITS[decision.limit or "runs"])
        await self._store(key_id, run_id, _stored_bytes(question, history, images), ask.options)
        # The question as the client asked it: a follow-up's run asks it with its context.
        metadata = {**ask.tags, "key": key_id, "api": surface.name, "question": question}
        if ask.earlier is not None:  # for whoever continues this run
            metadata |= recorded(history, named, question)
        if surface.keeps_session:
            metadata["session_id"] = session.id
            # The session names the run before the run exists: a race is refused here,
            # before anything is queued, and a session never loses a question it accepted.
            session.images += [content_hash(data) for data in new_images]
            session.runs.append((named, run_id))
            if not await self._sessions.save(session):
                await self._limits.end_run(key_id, run_id)
                await self._limits.unstore_run(key_id, run_id)
                raise _busy(None, surface.session_param)
        try:
            # Listed first: a run whose submit fails is skipped by the list, not lost from it.
            await self._recent.add(key_id, run_id)
            await self._runs.submit(
                follow_up(asked, history), images, ask.options, run_id=run_id, metadata=metadata
            )
        except BaseException:  # not queued: its slot and its bytes are the key's again
            with contextlib.suppress(RedisError):
                await self._limits.end_run(key_id, run_id)
                await self._limits.unstore_run(key_id, run_id)
            raise
        metrics.RUNS.labels(surface.name).inc()
        return Submitted(run_id, metadata.get("session_id"))

    async def _store(self, key_id: str, run_id: str, nbytes: int, options: RunOptions) -> None:
        """Count the run's bytes against the key's (kept as long as its record may be: the
        store's TTL after its last write, and it writes until its deadline), or refuse it
        (its slot freed again)."""
        ttl_s = self._settings.ORCH_RUN_TTL_S + math.ceil(options.timeout_s) + QUEUE_GRACE_S
        taken = await self._limits.store_run(key_id, run_id, nbytes, ttl_s=ttl_s)
        if taken.allowed:
            return
        await self._limits.end_run(key_id, run_id)
        raise _over_stored(nbytes, taken, self._limits.max_stored_bytes)

    def _may_record(self, options: RunOptions) -> None:
        cache = options.search_cache
        if cache is None or cache.mode != "record" or self._settings.GATEWAY_SEARCH_RECORDING:
            return
        raise ApiError(
            403,
            "this gateway does not record evaluations' searches (GATEWAY_SEARCH_RECORDING "
            "is off): replay a recorded namespace, or leave `search_cache` out",
            param="options.search_cache",
            reason="recording",
        )

    async def info(self, key_id: str, run_id: str) -> RunInfo:
        try:
            info = await self._runs.get(run_id)
        except RunNotFound:
            info = None
        if info is None or info.request.metadata.get("key") != key_id:
            raise ApiError(404, f"no run {run_id!r} (unknown, expired, or another key's)")
        return info

    async def recent(self, key_id: str, limit: int) -> list[RunInfo]:
        """The key's newest runs still in the store, newest first."""
        infos = await asyncio.gather(*map(self._found, await self._recent.newest(key_id, limit)))
        return [info for info in infos if info is not None]

    async def _found(self, run_id: str) -> RunInfo | None:
        try:
            return await self._runs.get(run_id)
        except RunNotFound:
            return None

    async def image(self, key_id: str, run_id: str, image_id: str) -> RunImage:
        """One of the key's runs' images: counted against its image reads per minute
        first; a crop cut again in the key's own queue (`Recutter`: fair between keys)."""
        reads = IMAGE_READS.format(self._settings.GATEWAY_IMAGE_READS_PER_MIN)
        _admit(await self._limits.image_read(key_id), "image_reads", reads)
        run = await self.info(key_id, run_id)
        began = time.perf_counter()
        try:
            found = await self._runs.image(run, image_id, tenant=key_id)
        except ImageNotFound as exc:
            raise ApiError(404, str(exc), param="image_id", reason="invalid") from None
        except RunNotFound:  # it expired just now
            raise ApiError(404, f"no run {run_id!r} (expired)") from None
        except ImagesBusy as exc:
            raise ApiError(
                503, str(exc), headers={"Retry-After": "1"}, reason="unavailable"
            ) from None
        kind = "crop" if found.crop else "input"
        metrics.RUN_IMAGE.labels(kind).observe(time.perf_counter() - began)
        return found

    async def follow(self, key_id: str, run_id: str, after: str = "0-0") -> AsyncIterator[RunEvent]:
        """One of the key's runs' events after `after`, until it ends; every API follows a
        run through here. The run's slot (and its pixels) is the key's again as soon as a
        follower sees it end, before its last event is handed on, so that the client's
        next ask is admitted; a follower that leaves early leaves the run going, its slot
        freed once it ends (the key's next admission finds it ended)."""
        await self.info(key_id, run_id)
        try:
            async for event in self._runs.events(run_id, after):
                if isinstance(event.data, RunFinished):
                    with contextlib.suppress(RedisError):  # the next admission frees it
                        await self._limits.end_run(key_id, run_id)
                yield event
        except RunNotFound:
            raise _lost(run_id) from None

    async def finished(self, key_id: str, run_id: str) -> RunInfo:
        """Follow a run to its end (the caller bounds the wait): what it came to."""
        async for _ in self.follow(key_id, run_id):
            pass
        return await self.info(key_id, run_id)

    async def cancel(self, key_id: str, run_id: str) -> RunInfo:
        await self.info(key_id, run_id)
        return await self._runs.cancel(run_id)

    async def _session(self, key_id: str, session_id: str | None, param: str) -> Session:
        if session_id is None:
            return self._sessions.new(key_id)
        session = await self._sessions.get(session_id, key_id)
        if session is None:
            raise ApiError(
                404,
                f"no session {session_id[:80]!r} (unknown, expired, or another key's)",
                param=param,
                reason="invalid",
            )
        return session

    async def _idle(self, session: Session, param: str) -> None:
        """A follow-up needs the answer before it: refused while the last question runs."""
        if session.runs and not await self._runs.finished([session.runs[-1][1]]):
            raise _busy(session.runs[-1][1], param)

    async def _images_of(self, ask: Ask, left: int) -> list[CheckedImage]:
        """The request's images, checked one by one within `left` pixels together."""
        images = []
        for number, source in enumerate(ask.images):
            param = f"{ask.surface.image_param}[{number}]"
            if isinstance(source, tuple):
                name, data = source
                checked = await self._inputs.image_bytes(
                    data, param=name or param, pixels_left=left
                )
            else:
                checked = await self._inputs.image(source, param=param, pixels_left=left)
            left -= checked.pixels
            images.append(checked)
        return images

    async def _earlier(self, session: Session) -> list[tuple[str, str]]:
        exchanges = []
        for question, run_id in session.runs:
            try:
                info = await self._runs.get(run_id)
            except RunNotFound:
                continue
            if info.result is not None and info.result.answer:
                exchanges.append((question, info.result.answer))
        return exchanges

    async def _stored(self, shas: Sequence[str], param: str) -> list[bytes]:
        images = []
        for sha in shas:
            data = await self._images.get(sha)
            if data is None:
                raise ApiError(
                    410,
                    "the session's images have expired; start a new session with them",
                    param=param,
                    reason="invalid",
                )
            images.append(data)
        return images

    async def _admission(self, timeout_s: float) -> None:
        live, backlog = await self._runs.admission()
        if not live:
            raise ApiError(
                503,
                "no orchestrator worker is running; retry later",
                headers={"Retry-After": "5"},
                reason="no_worker",
            )
        refusal = admit(backlog, self._settings.GATEWAY_MAX_BACKLOG, timeout_s)
        if refusal is not None:
            raise refusal


def _owned(options: RunOptions, key_id: str) -> RunOptions:
    """An evaluation's namespace is the key's own, whatever the client said its owner was:
    another key's replay of the same name reads another namespace (`hypereyes_search.
    recordings`)."""
    cache = options.search_cache
    if cache is None:
        return options
    owned = cache.model_copy(update={"owner": key_id})
    return options.model_copy(update={"search_cache": owned})


def admit(backlog: Backlog, max_backlog: int, timeout_s: float) -> ApiError | None:
    """Whether a run may join the queue: not past the backlog's bound, and not when, at the
    pace runs have been ending, it would wait for a worker longer than its own timeout (it
    would only time out later). `Retry-After` is when the queue will have drained enough at
    that pace (5 s without a pace to go by)."""
    wait_s = backlog.wait_s()
    if backlog.waiting >= max_backlog:
        over = backlog.waiting - max_backlog + 1
        retry = over / backlog.drain_per_s if backlog.drain_per_s > 0 else 5
        return ApiError(
            429,
            f"the service is busy ({backlog.waiting} runs waiting); retry in {_whole(retry)} s",
            headers={"Retry-After": str(_whole(retry))},
            reason="backlog",
        )
    if wait_s is not None and wait_s > timeout_s:
        retry = wait_s - timeout_s
        return ApiError(
            429,
            f"the queue would hold this run about {wait_s:.0f} s, past its timeout_s of "
            f"{timeout_s:g} s; retry in {_whole(retry)} s, or allow a longer timeout_s",
            headers={"Retry-After": str(_whole(retry))},
            reason="deadline",
        )
    return None


def _whole(seconds: float) -> int:
    return max(1, min(300, math.ceil(seconds)))


def _busy(running: str | None, param: str) -> ApiError:
    """A follow-up while the session's last question (the run `running`, or one asked at
    the same moment) is still being answered."""
    which = f"the session's last question (run {running})" if running else "another question"
    return ApiError(
        409,
        f"{which} is still being answered in this session; ask the follow-up once it has "
        "its answer, or start a new session",
        param=param,
        reason="session_busy",
    )


IMAGE_READS = "{} image reads per minute (GATEWAY_IMAGE_READS_PER_MIN)"
"""What a key's 429 on `/v1/runs/{id}/images/…` is over."""
_KEY_LIMITS = {
    "runs": ("concurrency", "runs at once"),
    "pixels": ("pixels", "images in flight (decoded pixels of its runs together)"),
}
"""A key's run limit that refused: the rejection's reason, and what the limit is of."""


def _admit(decision: Decision, reason: str, what: str) -> None:
    if decision.allowed:
        return
    raise ApiError(
        429,
        f"over this key's limit of {what}; retry in {decision.retry_after_s} s",
        headers={"Retry-After": str(decision.retry_after_s)},
        reason=reason,
    )


MB = 1_000_000
RUN_RECORD_BYTES = 64_000
"""What a run's record and events take in the store beside its images and question: its
checkpointed conversation, its results, its events (docs/security.md#bytes-stored)."""


def _stored_bytes(question: str, history: Sequence[tuple[str, str]], images: list[bytes]) -> int:
    """What a run makes the store keep: every image it sees (a session's are stored again,
    their TTL renewed), its question and context, its record."""
    text = len(question.encode()) + sum(len(q.encode()) + len(a.encode()) for q, a in history)
    return sum(map(len, images)) + text + RUN_RECORD_BYTES


def _over_stored(nbytes: int, taken: Taken, limit: int) -> ApiError:
    needs = f"this run needs {nbytes / MB:,.1f} MB"
    if nbytes > limit:
        return ApiError(
            413,
            f"{needs}, more than this key may store in all ({limit / MB:,.0f} MB: "
            "GATEWAY_MAX_KEY_STORED_MB); send fewer or smaller images",
            reason="stored",
        )
    held = f"this key stores {taken.held_bytes / MB:,.1f} MB of its limit of {limit / MB:,.0f} MB"
    what = "(its runs' images and records until they expire, its recorded searches)"
    if taken.frees_in_s is None:
        return ApiError(
            429,
            f"{held} {what}, and {needs}: its recorded searches hold the rest until deleted; "
            "forget a recorded namespace (`hypereyes eval forget NAME`) to free room",
            headers={"Retry-After": str(3600)},
            reason="stored",
        )
    retry = max(1, math.ceil(taken.frees_in_s))
    return ApiError(
        429,
        f"{held} {what}, and {needs}: enough of it expires in {_duration(retry)}",
        headers={"Retry-After": str(retry)},
        reason="stored",
    )


def _duration(seconds: int) -> str:
    hours, rest = divmod(seconds, 3600)
    minutes = math.ceil(rest / 60)
    if hours == 0:
        return f"{minutes} min" if seconds >= 60 else f"{seconds} s"
    return f"{hours} h {minutes} min"


def _lost(run_id: str) -> ApiError:
    """A run followed whose record vanished: Redis restarted without its last writes (a
    crash of its machine), or it expired. Nothing more will come of it."""
    metrics.LOST.inc()
    return ApiError(
        503,
        f"the run {run_id} is gone from the service's store (it lost its last writes in a "
        "restart): it will not finish; submit the question again",
        headers={"Retry-After": "1"},
    )
