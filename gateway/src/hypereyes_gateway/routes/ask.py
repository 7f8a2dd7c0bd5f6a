"""`POST /v1/ask`: a question about images; the answer, or the run's events as they come."""

import asyncio
from collections.abc import AsyncIterator

from fastapi import APIRouter, Request, Response
from fastapi.sse import EventSourceResponse

from hypereyes_api.runs import RunInfo, RunOptions
from hypereyes_api.v1 import AskOptions, AskResponse
from hypereyes_gateway import forms, sse
from hypereyes_gateway.deps import GatewayDep, KeyId
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.gateway import QUEUE_GRACE_S, Ask, Gateway, Submitted
from hypereyes_gateway.openapi import errors, run_event_stream
from hypereyes_gateway.routes.runs import stream

router = APIRouter(tags=["ask"])


@router.post(
    "/v1/ask",
    response_model=AskResponse,
    response_model_exclude_none=True,
    responses={
        **run_event_stream(
            "The answer; or, with `options.stream` or `Accept: text/event-stream`, the run's "
            "events.",
            queued=True,
        ),
        **errors(400, 401, 403, 404, 409, 410, 413, 415, 422, 429, 503, 504),
    },
    openapi_extra=forms.ASK_BODY,
)
async def ask(
    request: Request, response: Response, gateway: GatewayDep, key_id: KeyId
) -> AskResponse | EventSourceResponse:
    """Ask a question about images; the answer, or (`options.stream` or `Accept:
    text/event-stream`) the run's events as Server-Sent Events."""
    body, uploads = await forms.ask_body(request)
    submitted = await gateway.submit(
        key_id,
        Ask(
            question=body.question,
            images=[*body.images, *uploads],
            options=_run_options(body.options),
            session_id=body.session_id,
        ),
    )
    run_id, trajectory = submitted.run_id, body.options.include_trajectory
    headers = {"Location": f"/v1/runs/{run_id}", "X-Run-Id": run_id}
    if body.options.stream or "text/event-stream" in request.headers.get("accept", ""):
        events = stream(gateway, key_id, run_id, "0-0", trajectory=trajectory)
        return EventSourceResponse(_queued_then(submitted, events), headers=headers)
    info = await _wait(gateway, key_id, run_id, body.options.timeout_s)
    response.headers.update(headers)
    return AskResponse.of(info, trajectory=trajectory)


RUN_QUEUED = "run.queued"
"""The first event of a `/v1/ask` stream, before the run's own: the run as `GET
/v1/runs/{id}` answers it when queued, so a client that reads only the body (or lost the
headers) knows which run to resume. It has no `id:`: it is not one of the run's events."""


async def _queued_then(submitted: Submitted, events: AsyncIterator[bytes]) -> AsyncIterator[bytes]:
    queued = AskResponse(id=submitted.run_id, session_id=submitted.session_id, status="queued")
    yield sse.frame(RUN_QUEUED, queued.model_dump(exclude_none=True))
    async for event in events:
        yield event


def _run_options(options: AskOptions) -> RunOptions:
    return RunOptions(
        max_turns=options.max_turns,
        max_tool_calls=options.max_tool_calls,
        temperature=options.temperature,
        seed=options.seed,
        timeout_s=options.timeout_s,
        search_cache=options.search_cache,
    )


async def _wait(gateway: Gateway, key_id: str, run_id: str, timeout_s: float) -> RunInfo:
    try:
        async with asyncio.timeout(timeout_s + QUEUE_GRACE_S):
            return await gateway.finished(key_id, run_id)
    except TimeoutError:
        raise ApiError(504, f"the run has not finished; follow it at /v1/runs/{run_id}") from None
