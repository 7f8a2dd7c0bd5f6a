"""`/v1/runs/{run_id}`: a run's state, its events as Server-Sent Events, cancelling it."""

from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Header, Query, Response
from fastapi.sse import EventSourceResponse
from redis.exceptions import RedisError

from hypereyes_gateway import metrics, sse
from hypereyes_gateway.api import AskResponse
from hypereyes_gateway.deps import GatewayDep, KeyId
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.gateway import Gateway
from hypereyes_gateway.openapi import errors, run_event_stream
from hypereyes_orchestrator.client import TooSlow
from hypereyes_orchestrator.events import EventId, RunFinished

router = APIRouter(prefix="/v1/runs/{run_id}", tags=["runs"])


@router.get(
    "",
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
    "/events",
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
    (or `?after=`), until `run.finished`."""
    await gateway.info(key_id, run_id)
    start = last_event_id or after or "0-0"
    return EventSourceResponse(stream(gateway, key_id, run_id, start, False, release=False))


@router.post(
    "/cancel",
    response_model=AskResponse,
    response_model_exclude_none=True,
    responses=errors(401, 404, 422),
)
async def cancel(gateway: GatewayDep, key_id: KeyId, run_id: str) -> AskResponse:
    """Cancel a run: a queued one ends now, a running one within about a second."""
    return AskResponse.of(await gateway.cancel(key_id, run_id))


async def stream(
    gateway: Gateway, key_id: str, run_id: str, after: str, trajectory: bool, *, release: bool
) -> AsyncIterator[bytes]:
    """The run's events as SSE frames; `release`: free the key's run slot at the end (a
    client that leaves early keeps it until the run ends and the next admission sees so)."""
    metrics.STREAMS.inc()
    try:
        async for event in sse.with_keepalive(gateway.events(key_id, run_id, after)):
            if isinstance(event, bytes):
                yield event
                continue
            if not isinstance(event.data, RunFinished):
                yield sse.frame(event.type, event.data, id=event.id)
                continue
            # The last event: the run as /v1/runs/{id} answers it (with its id and session).
            if release:
                await gateway.release(key_id, run_id)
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
