"""`/v1/runs`: a key's recent runs; a run's state, its events as Server-Sent Events, its
images, cancelling it."""

import asyncio
from collections.abc import AsyncIterator, Coroutine
from typing import Annotated, Any

from fastapi import APIRouter, Header, Path, Query, Request, Response
from fastapi.sse import EventSourceResponse
from redis.exceptions import RedisError

from hypereyes.errors import CLIENT_CLOSED
from hypereyes_api.events import EventId, RunFinished
from hypereyes_api.v1 import AskResponse, RunList, RunListItem
from hypereyes_gateway import metrics, sse
from hypereyes_gateway.deps import GatewayDep, KeyId
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.gateway import Gateway
from hypereyes_gateway.openapi import errors, run_event_stream
from hypereyes_orchestrator.client import RunImage, TooSlow

router = APIRouter(prefix="/v1/runs", tags=["runs"])
LISTED_CHARS = 300
"""Of a question, what the list shows."""
IMAGE_CACHE = "private, max-age=86400, immutable"
"""A run's image never changes: the browser may keep it, for its own key only."""


@router.get("", response_model_exclude_none=True, responses=errors(401, 422))
async def recent(
    gateway: GatewayDep, key_id: KeyId, limit: Annotated[int, Query(ge=1, le=100)] = 20
) -> RunList:
    """The key's most recent runs (the last 100 at most, while the store keeps them),
    newest first."""
    runs = []
    for info in await gateway.recent(key_id, limit):
        result = info.result
        runs.append(
            RunListItem(
                id=info.id,
                status=info.status,
                question=info.asked[:LISTED_CHARS],
                session_id=info.request.metadata.get("session_id"),
                created_at=info.created_at,
                finished_at=info.finished_at,
                answer=result.answer if result else None,
                error=result.error if result else None,
            )
        )
    return RunList(runs=runs)


@router.get(
    "/{run_id}",
    response_model=AskResponse,
    response_model_exclude_none=True,
    responses=errors(401, 404, 422),
)
async def run(
    gateway: GatewayDep, key_id: KeyId, run_id: str, trajectory: bool = False
) -> AskResponse:
    """A run's state: queued, running, or finished with its answer."""
    return AskResponse.of(await gateway.info(key_id, run_id), trajectory=trajectory)


@router.get(
    "/{run_id}/images/{image_id}",
    response_class=Response,
    responses={
        200: {
            "content": {"image/png": {}, "image/jpeg": {}, "image/webp": {}},
            "description": "The image: an input as it was sent, a crop as a PNG.",
        },
        **errors(401, 404, 422, 503),
    },
)
async def image(
    request: Request,
    gateway: GatewayDep,
    key_id: KeyId,
    run_id: str,
    image_id: Annotated[str, Path(pattern=r"^img_\d{1,4}$", examples=["img_1"])],
) -> Response:
    """One of the run's images by its id in the run (`img_0` is the first input; the
    crops follow, as the run's `tool.started` events name them)."""
    found = await _unless_the_client_leaves(request, gateway.image(key_id, run_id, image_id))
    if found is None:  # nobody to answer; the status is for the request's metrics
        return Response(status_code=CLIENT_CLOSED)
    headers = {"Cache-Control": IMAGE_CACHE, "X-Content-Type-Options": "nosniff"}
    return Response(found.data, media_type=found.media_type, headers=headers)


async def _unless_the_client_leaves(
    request: Request, work: Coroutine[Any, Any, RunImage]
) -> RunImage | None:
    """`work`, cancelled once the client disconnects (then None): Starlette lets a handler
    run on after its client left (only a streaming response listens for it), and a crop
    waiting to be cut would wait on for nobody, then be cut (`Recutter`)."""
    task = asyncio.ensure_future(work)
    left = asyncio.ensure_future(_disconnected(request))
    try:
        await asyncio.wait((task, left), return_when=asyncio.FIRST_COMPLETED)
    finally:
        left.cancel()
        if not task.done():
            task.cancel()
            await asyncio.wait((task,))  # its own clean-up done (it leaves its queue)
    return None if task.cancelled() else task.result()


async def _disconnected(request: Request) -> None:
    """Once the client has gone (a GET's body is read at once; then only this comes)."""
    while (await request.receive())["type"] != "http.disconnect":
        pass


@router.get(
    "/{run_id}/events",
    # No media type of its own: the 200 is documented as the event stream alone.
    response_class=Response,
    responses={
        **run_event_stream("The run's events, from the start or after `Last-Event-ID`."),
        **errors(401, 404, 422),
    },
)
async def events(
    gateway: GatewayDep,
    key_id: KeyId,
    run_id: str,
    last_event_id: Annotated[EventId | None, Header()] = None,
    after: Annotated[EventId | None, Query()] = None,
) -> EventSourceResponse:
    """The run's events as Server-Sent Events, from the start or after `Last-Event-ID`
    (or `?after=`), until `run.finished`; from an id at or past the run's end, nothing,
    and the stream closes once the run has ended."""
    await gateway.info(key_id, run_id)
    start = last_event_id or after or "0-0"
    return EventSourceResponse(stream(gateway, key_id, run_id, start, trajectory=False))


@router.post(
    "/{run_id}/cancel",
    response_model=AskResponse,
    response_model_exclude_none=True,
    responses=errors(401, 404, 422),
)
async def cancel(gateway: GatewayDep, key_id: KeyId, run_id: str) -> AskResponse:
    """Cancel a run: a queued one ends now, a running one within about a second."""
    return AskResponse.of(await gateway.cancel(key_id, run_id))


async def stream(
    gateway: Gateway, key_id: str, run_id: str, after: str, *, trajectory: bool
) -> AsyncIterator[bytes]:
    """The run's events as SSE frames, the last one the run as `/v1/runs/{id}` answers it."""
    metrics.STREAMS.inc()
    try:
        async for event in sse.with_keepalive(gateway.follow(key_id, run_id, after)):
            if isinstance(event, bytes):
                yield event
                continue
            if not isinstance(event.data, RunFinished):
                yield sse.frame(event.type, event.data, id=event.id)
                continue
            # The last event: the run as /v1/runs/{id} answers it (with its id and session).
            info = await gateway.info(key_id, run_id)
            finished = AskResponse.of(info, trajectory=trajectory).model_dump(exclude_none=True)
            yield sse.frame(event.type, finished, id=event.id)
    except (TooSlow, RedisError) as exc:  # the stream has begun: its last event says so
        yield sse.frame(STREAM_ERROR, _cut_off(run_id, exc))
    except ApiError as exc:  # the run is gone: nothing to resume
        yield sse.frame(STREAM_ERROR, {"message": exc.message, "run_id": run_id})
    finally:
        metrics.STREAMS.dec()


STREAM_ERROR = "stream.error"
"""The last event of a stream cut off before its run ended; the run goes on."""


def _cut_off(run_id: str, exc: Exception) -> dict[str, str]:
    why = (
        "this client read the run's events too slowly"
        if isinstance(exc, TooSlow)
        else f"the service's store failed ({type(exc).__name__})"
    )
    return {
        "message": f"{why}; the run goes on: resume with GET /v1/runs/{run_id}/events "
        "and the last event id received as Last-Event-ID",
        "run_id": run_id,
    }
