"""`POST /v1/chat/completions` and `GET /v1/models`, as the `openai` SDK speaks them: the
agent's answer to the last user message (`conversation`), its search steps as
`reasoning_content` (`serving`)."""

import asyncio
import functools

from fastapi import APIRouter, Depends, Response
from fastapi.sse import EventSourceResponse

from hypereyes.openai_chat import ModelCard, ModelList
from hypereyes_api.runs import RunInfo
from hypereyes_gateway import sse
from hypereyes_gateway.deps import AppParts, GatewayDep, KeyId, api_key
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.gateway import CHAT, QUEUE_GRACE_S, Gateway
from hypereyes_gateway.openai.chat.protocol import ChatRequest, Completion
from hypereyes_gateway.openai.chat.serving import RunCompletion, chunks, finished
from hypereyes_gateway.openai.conversation import conversation
from hypereyes_gateway.openai.served import (
    check_model,
    ignored_header,
    run_options,
    step_texts,
)
from hypereyes_gateway.openapi import CHAT_STREAM, event_stream, openai_errors

# A body without a Content-Type is read as JSON, as it always was here (the SDK sends one).
router = APIRouter(prefix="/v1", tags=["OpenAI"], strict_content_type=False)


@router.get("/models", responses=openai_errors(401), dependencies=[Depends(api_key)])
async def models(app: AppParts) -> ModelList:
    """The one model served: the HyperEyes agent."""
    model = app.settings.GATEWAY_MODEL
    return ModelList(data=[ModelCard(id=model, created=app.started, owned_by="hypereyes")])


@router.post(
    "/chat/completions",
    response_model=Completion,
    responses={
        **event_stream(
            "With `stream`: `chat.completion.chunk` events, then `[DONE]`.", CHAT_STREAM
        ),
        **openai_errors(400, 401, 404, 413, 429, 502, 503, 504),
    },
)
async def completions(
    body: ChatRequest, response: Response, app: AppParts, gateway: GatewayDep, key_id: KeyId
) -> Completion | EventSourceResponse:
    """An OpenAI-compatible chat completion: the agent's answer to the last user
    message, its search steps as `reasoning_content`. Parameters it does not use are
    ignored, and named in `X-HyperEyes-Ignored-Params`."""
    headers = ignored_header(body.ignored, "chat completion")
    response.headers.update(headers)
    model = app.settings.GATEWAY_MODEL
    check_model(body.model, model)
    chat = conversation(body.messages)
    options = run_options(body.temperature, body.top_p, body.seed)
    submitted = await gateway.submit(key_id, chat.ask(options, CHAT))
    run_id = submitted.run_id  # chat completions keep no session
    completion = RunCompletion(run_id, model, body.token_limit)
    if body.stream:
        usage = bool(body.stream_options and body.stream_options.include_usage)
        events = sse.with_keepalive(gateway.follow(key_id, run_id))
        frames = chunks(completion, events, functools.partial(gateway.info, key_id, run_id), usage)
        return EventSourceResponse(frames, headers=headers)
    try:
        async with asyncio.timeout(options.timeout_s + QUEUE_GRACE_S):
            info, reasoning = await _collect(gateway, key_id, run_id)
    except TimeoutError:
        raise ApiError(504, f"the run has not finished (run {run_id})") from None
    return completion.response(finished(info), reasoning)


async def _collect(gateway: Gateway, key_id: str, run_id: str) -> tuple[RunInfo, str]:
    reasoning = await step_texts(gateway, key_id, run_id)
    return await gateway.info(key_id, run_id), "".join(reasoning)
