"""`/v1/responses`: OpenAI's Responses API over the agent's durable runs, as the `openai`
SDK's `client.responses` speaks it — plain, streamed, and in the background (`background:
true` answers at once with the run queued behind it; `GET /v1/responses/{id}` reads it,
`?stream=true&starting_after=N` resumes its events, `…/cancel` cancels it), and
`previous_response_id` continuing the chain of responses that ends at it (`chain.py`)."""

import asyncio
import functools
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, Query, Response
from fastapi.sse import EventSourceResponse

from hypereyes_api.runs import RunInfo
from hypereyes_gateway import sse
from hypereyes_gateway.chain import Earlier
from hypereyes_gateway.deps import AppParts, GatewayDep, KeyId
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.gateway import QUEUE_GRACE_S, RESPONSES, Gateway
from hypereyes_gateway.openai.conversation import conversation
from hypereyes_gateway.openai.responses import protocol
from hypereyes_gateway.openai.responses.serving import (
    Asked,
    RunResponse,
    response_events,
    run_id_of,
)
from hypereyes_gateway.openai.served import (
    check_model,
    ignored_header,
    run_options,
    step_texts,
)
from hypereyes_gateway.openapi import RESPONSE_STREAM, event_stream, openai_errors

router = APIRouter(prefix="/v1/responses", tags=["OpenAI"], strict_content_type=False)


@router.post(
    "",
    response_model=protocol.Response,
    response_model_exclude_none=True,
    responses={
        **event_stream(
            "With `stream`: the Responses API's events, each numbered.", RESPONSE_STREAM
        ),
        **openai_errors(400, 401, 404, 409, 410, 413, 429, 503, 504),
    },
)
async def create(
    body: protocol.ResponseRequest,
    response: Response,
    app: AppParts,
    gateway: GatewayDep,
    key_id: KeyId,
) -> protocol.Response | EventSourceResponse:
    """A response of the agent to `input`: at once with `background` (the run queued),
    as events with `stream`, else once the run has ended."""
    headers = ignored_header(body.ignored, "response")
    response.headers.update(headers)
    model = app.settings.GATEWAY_MODEL
    check_model(body.model, model)
    chat = conversation(body.messages(), param="input")
    earlier = await _continued(gateway, key_id, body.previous_response_id)
    asked = Asked(body.background, body.previous_response_id, body.max_output_tokens)
    options = run_options(body.temperature, body.top_p, body.seed)
    ask = chat.ask(options, RESPONSES, tags=asked.tags(), earlier=earlier)
    submitted = await gateway.submit(key_id, ask)
    run_id = submitted.run_id
    if body.stream:
        return EventSourceResponse(_stream(gateway, key_id, run_id, model), headers=headers)
    if body.background:
        return RunResponse(await gateway.info(key_id, run_id), model).object()
    try:
        async with asyncio.timeout(options.timeout_s + QUEUE_GRACE_S):
            found = await step_texts(gateway, key_id, run_id)
    except TimeoutError:
        raise ApiError(504, f"the run has not finished (run {run_id})") from None
    return RunResponse(await gateway.info(key_id, run_id), model).object(found)


@router.get(
    "/{response_id}",
    response_model=protocol.Response,
    response_model_exclude_none=True,
    responses={
        **event_stream(
            "With `stream=true`: its events, after `starting_after` when given.",
            RESPONSE_STREAM,
        ),
        **openai_errors(400, 401, 404),
    },
)
async def retrieve(
    response_id: str,
    app: AppParts,
    gateway: GatewayDep,
    key_id: KeyId,
    *,
    stream: bool = False,
    starting_after: Annotated[int, Query(ge=-1)] = -1,
) -> protocol.Response | EventSourceResponse:
    """The response as it stands; with `stream=true`, its events (all of them again, or
    those after the sequence number `starting_after`) until it ends."""
    run_id = run_id_of(response_id)
    info = await _info(gateway, key_id, response_id)
    model = app.settings.GATEWAY_MODEL
    if stream:
        return EventSourceResponse(_stream(gateway, key_id, run_id, model, starting_after))
    if info.result is None:
        return RunResponse(info, model).object()
    return RunResponse(info, model).object(await step_texts(gateway, key_id, run_id))


@router.post(
    "/{response_id}/cancel",
    response_model=protocol.Response,
    response_model_exclude_none=True,
    responses=openai_errors(401, 404),
)
async def cancel(
    response_id: str, app: AppParts, gateway: GatewayDep, key_id: KeyId
) -> protocol.Response:
    """Cancel the response's run: a queued one ends now, a running one within about a
    second (read it again to see it `cancelled`)."""
    await _info(gateway, key_id, response_id)
    info = await gateway.cancel(key_id, run_id_of(response_id))
    return RunResponse(info, app.settings.GATEWAY_MODEL).object()


@router.get(
    "/{response_id}/input_items",
    response_model=protocol.InputItemList,
    responses=openai_errors(401, 404),
)
async def input_items(
    response_id: str, app: AppParts, gateway: GatewayDep, key_id: KeyId
) -> protocol.InputItemList:
    """What the response was asked: the question as sent, and the run's images (a
    session's included), as URLs of `/v1/runs/{run_id}/images/…`: under
    GATEWAY_PUBLIC_BASE_URL, else relative to the gateway (never built from the request's
    Host, which the client chooses)."""
    info = await _info(gateway, key_id, response_id)
    images = [
        {
            "type": "input_image",
            "image_url": app.settings.public_url(f"/v1/runs/{info.id}/images/img_{n}"),
            "detail": "auto",
        }
        for n in range(len(info.request.images))
    ]
    text = {"type": "input_text", "text": info.asked}
    item_id = "msg_in_" + info.id.removeprefix("run_")
    item: dict[str, Any] = {"id": item_id, "type": "message", "role": "user"}
    item |= {"status": "completed", "content": [text, *images]}
    return protocol.InputItemList(data=[item], first_id=item_id, last_id=item_id)


async def _info(
    gateway: Gateway, key_id: str, response_id: str, *, param: str | None = None, to: str = ""
) -> RunInfo:
    """The key's response `response_id`, else a 404 that names it (`to`: what for)."""
    try:
        return await gateway.info(key_id, run_id_of(response_id))
    except ApiError as exc:
        if exc.status != 404:
            raise
        raise ApiError(
            404,
            f"no response {response_id[:100]!r}{to} (unknown, expired, or another key's)",
            param=param,
        ) from None


_ASKED_BY = {
    "ask": "/v1/ask (its session goes on with `session_id`)",
    "chat": "/v1/chat/completions",
}


async def _continued(gateway: Gateway, key_id: str, previous: str | None) -> Earlier:
    """What a response continues: the chain that ends at its previous response, read from
    that response's run alone (whatever else continued it). It must have ended."""
    if previous is None:
        return Earlier()
    param = "previous_response_id"
    info = await _info(gateway, key_id, previous, param=param, to=" to continue")
    api = info.request.metadata.get("api")
    if api != "responses":
        raise ApiError(
            400,
            f"the response {previous[:100]!r} can't be continued: its run was asked by "
            f"{_ASKED_BY.get(api or '', 'another API')}, not /v1/responses",
            param=param,
        )
    if info.result is None:
        raise ApiError(
            409,
            f"the response {previous[:100]!r} is still being answered; continue it once it "
            "has ended",
            param=param,
            reason="session_busy",
        )
    return Earlier.after(info)


def _stream(
    gateway: Gateway, key_id: str, run_id: str, model: str, starting_after: int = -1
) -> AsyncIterator[bytes]:
    events = sse.with_keepalive(gateway.follow(key_id, run_id))
    info = functools.partial(gateway.info, key_id, run_id)
    return response_events(run_id, model, events, info, starting_after)
