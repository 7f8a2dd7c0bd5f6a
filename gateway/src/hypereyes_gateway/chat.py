"""`POST /v1/chat/completions` and `GET /v1/models`, as the `openai` SDK speaks them.

The last user message is the question (its text parts) and its images (`image_url`
parts: data URLs or http(s) URLs the gateway fetches); earlier user and assistant
messages become the question's context (`hypereyes.protocol.prompts.follow_up`); system
and developer messages are not passed on (the policy's system prompt is the one it was
trained with). The answer is the assistant `content`; the search steps are
`reasoning_content`, streamed as deltas as vLLM and DeepSeek do; `usage` counts every
turn; `hypereyes` carries the run id, status, tool rounds and invocations.
"""

import asyncio
import json
import time
from collections.abc import AsyncIterator, Sequence
from typing import Annotated, Any, Literal

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from fastapi.sse import EventSourceResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from hypereyes.errors import describe_location
from hypereyes_gateway import sse, steps
from hypereyes_gateway.api import ImageInput
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.gateway import Ask, Gateway
from hypereyes_gateway.settings import GatewaySettings
from hypereyes_orchestrator.api import RunInfo, RunOptions, RunResult

MAX_URL_CHARS = 2048
CHARS_PER_TOKEN = 4
"""`max_tokens` caps the answer at about this many characters per token."""
UNSUPPORTED = {
    "tools": "tool definitions (the agent's tools are its own)",
    "tool_choice": "tool choice",
    "functions": "functions",
    "function_call": "function calls",
    "parallel_tool_calls": "tool calls",
    "audio": "audio output",
    "response_format": "response formats",
    "logit_bias": "logit bias",
    "prediction": "predicted outputs",
    "stop": "stop sequences (the agent's turns have their own)",
}


class _Text(BaseModel):
    type: Literal["text"]
    text: str


class _ImageURL(BaseModel):
    url: str
    detail: str | None = None


class _Image(BaseModel):
    type: Literal["image_url"]
    image_url: _ImageURL


Part = Annotated[_Text | _Image, Field(discriminator="type")]


class Message(BaseModel):
    role: Literal["system", "developer", "user", "assistant"]
    content: str | list[Part] | None = None
    name: str | None = None


class StreamOptions(BaseModel):
    include_usage: bool = False


class ChatRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    model: str
    messages: Annotated[list[Message], Field(min_length=1)]
    stream: bool = False
    stream_options: StreamOptions | None = None
    temperature: Annotated[float, Field(ge=0, le=2)] | None = None
    top_p: Annotated[float, Field(gt=0, le=1)] | None = None
    seed: int | None = None
    max_tokens: Annotated[int, Field(ge=1)] | None = None
    max_completion_tokens: Annotated[int, Field(ge=1)] | None = None
    n: Annotated[int, Field(ge=1)] | None = None
    logprobs: bool | None = None
    top_logprobs: int | None = None
    modalities: list[str] | None = None
    user: str | None = None
    metadata: dict[str, str] | None = None
    presence_penalty: float | None = None
    frequency_penalty: float | None = None
    store: bool | None = None


def install(app: FastAPI, gateway: Gateway, settings: GatewaySettings, key: Any) -> None:
    model = settings.GATEWAY_MODEL
    created = int(time.time())
    document(app)

    @app.get("/v1/models")
    async def models(key_id: key) -> dict[str, Any]:
        """The one model served: the HyperEyes agent."""
        entry = {"id": model, "object": "model", "created": created, "owned_by": "hypereyes"}
        return {"object": "list", "data": [entry]}

    @app.post("/v1/chat/completions", openapi_extra=_CHAT_BODY)
    async def completions(request: Request, key_id: key) -> Response:
        """An OpenAI-compatible chat completion: the agent's answer to the last user
        message, its search steps as `reasoning_content`."""
        body = _parse(await request.body(), model)
        question, images, history = _conversation(body.messages)
        options = RunOptions(
            temperature=body.temperature if body.temperature is not None else 0.0,
            top_p=body.top_p if body.top_p is not None else 1.0,
            seed=body.seed,
        )
        run_id = await gateway.submit(
            key_id,
            Ask(
                question=question,
                images=images,
                options=options,
                history=history,
                api="chat",
                question_param="messages",
                image_param="image_url",
                keep_session=False,
            ),
        )
        cap = body.max_completion_tokens or body.max_tokens
        completion = _Completion(run_id, model, cap)
        if body.stream:
            usage = bool(body.stream_options and body.stream_options.include_usage)
            return EventSourceResponse(_stream(gateway, key_id, completion, usage))
        try:
            async with asyncio.timeout(options.timeout_s + 120):
                info, reasoning = await _collect(gateway, key_id, run_id)
        except TimeoutError:
            raise ApiError(504, f"the run has not finished (run {run_id})") from None
        return JSONResponse(completion.response(_finished(info), reasoning))


_CHAT_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ChatRequest"}}},
    }
}


def document(app: FastAPI) -> None:
    """Put the chat request's schema in the OpenAPI document: the route reads its body
    itself (to name unsupported parameters), so FastAPI can't see the model."""
    make = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = make()
        chat = ChatRequest.model_json_schema(ref_template="#/components/schemas/{model}")
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        components.update(chat.pop("$defs", {}))
        components["ChatRequest"] = chat
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def _parse(raw: bytes, model: str) -> ChatRequest:
    try:
        data = json.loads(raw)
    except ValueError:
        raise ApiError(400, "the body is not valid JSON", reason="invalid") from None
    if not isinstance(data, dict):
        raise ApiError(400, "the body must be a JSON object", reason="invalid")
    for name, what in UNSUPPORTED.items():
        if data.get(name) is not None:
            raise ApiError(400, f"`{name}` is not supported: {what}", param=name, reason="invalid")
    try:
        body = ChatRequest.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        param = describe_location(first.get("loc", ()))
        raise ApiError(400, f"{param}: {first['msg']}", param=param, reason="invalid") from None
    if (body.n or 1) > 1:
        raise ApiError(400, "`n` > 1 is not supported: one answer per run", param="n")
    if body.logprobs or body.top_logprobs:
        raise ApiError(400, "`logprobs` is not supported", param="logprobs", reason="invalid")
    if body.modalities and set(body.modalities) != {"text"}:
        raise ApiError(400, "only the text modality is supported", param="modalities")
    if body.model != model:
        raise ApiError(404, f"the model `{body.model}` does not exist; this server has `{model}`")
    return body


def _conversation(
    messages: Sequence[Message],
) -> tuple[str, list[ImageInput], list[tuple[str, str]]]:
    """The question, every image of the user messages, and the earlier exchanges."""
    turns = [m for m in messages if m.role in ("user", "assistant")]
    if not turns or turns[-1].role != "user":
        raise ApiError(400, "the last message must be the user's question", param="messages")
    images = [
        _image(part.image_url.url)
        for m in turns
        if m.role == "user" and isinstance(m.content, list)
        for part in m.content
        if isinstance(part, _Image)
    ]
    history: list[tuple[str, str]] = []
    asked: list[str] = []
    for message in turns[:-1]:
        if message.role == "user":
            asked.append(_text(message))
        elif asked:
            history.append(("\n".join(asked), _text(message)))
            asked = []
    question = "\n".join([*asked, _text(turns[-1])])
    return question, images, history


def _image(url: str) -> ImageInput:
    if url.startswith("data:"):
        return ImageInput(data=url)
    if len(url) > MAX_URL_CHARS:
        raise ApiError(400, f"an image URL is over {MAX_URL_CHARS} characters", param="messages")
    return ImageInput(url=url)


def _text(message: Message) -> str:
    if isinstance(message.content, str):
        return message.content
    return "\n".join(p.text for p in message.content or [] if isinstance(p, _Text))


async def _collect(gateway: Gateway, key_id: str, run_id: str) -> tuple[RunInfo, str]:
    reasoning = []
    async for event in gateway.events(key_id, run_id):
        text = steps.describe(event)
        if text:
            reasoning.append(text)
    await gateway.release(key_id, run_id)
    return await gateway.info(key_id, run_id), "".join(reasoning)


def _finished(info: RunInfo) -> RunResult:
    result = info.result
    if result is None:  # a finished run always has one; an expired one doesn't
        raise ApiError(502, f"the run {info.id} has no result")
    if result.status in ("failed", "cancelled"):
        raise ApiError(502, f"the run {result.status}: {result.error} (run {info.id})")
    if result.status == "timeout":
        raise ApiError(504, f"the run timed out: {result.error} (run {info.id})")
    return result


class _Completion:
    def __init__(self, run_id: str, model: str, cap: int | None) -> None:
        self.run_id = run_id
        self.id = f"chatcmpl-{run_id.removeprefix('run_')}"
        self.model = model
        self.created = int(time.time())
        self.cap = cap

    def answer(self, result: RunResult) -> tuple[str, str]:
        """The content and the finish reason: `length` when capped or out of budget."""
        text = result.answer or ""
        if result.status == "budget_exhausted":
            return text, "length"
        if self.cap is not None and len(text) > self.cap * CHARS_PER_TOKEN:
            return text[: self.cap * CHARS_PER_TOKEN], "length"
        return text, "stop"

    def usage(self, result: RunResult) -> dict[str, int]:
        return result.usage.model_dump(include={"prompt_tokens", "completion_tokens"}) | {
            "total_tokens": result.usage.total_tokens
        }

    def extra(self, result: RunResult) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "status": result.status,
            "tool_rounds": result.tool_rounds,
            "tool_invocations": result.tool_invocations,
        }

    def response(self, result: RunResult, reasoning: str) -> dict[str, Any]:
        content, finish = self.answer(result)
        message = {"role": "assistant", "content": content, "reasoning_content": reasoning}
        return {
            "id": self.id,
            "object": "chat.completion",
            "created": self.created,
            "model": self.model,
            "choices": [
                {"index": 0, "message": message, "finish_reason": finish, "logprobs": None}
            ],
            "usage": self.usage(result),
            "hypereyes": self.extra(result),
        }

    def chunk(self, delta: dict[str, Any], finish: str | None = None) -> dict[str, Any]:
        choice = {"index": 0, "delta": delta, "finish_reason": finish, "logprobs": None}
        return self._chunk([choice])

    def _chunk(self, choices: list[dict[str, Any]], **extra: Any) -> dict[str, Any]:
        return {
            "id": self.id,
            "object": "chat.completion.chunk",
            "created": self.created,
            "model": self.model,
            "choices": choices,
            **extra,
        }

    def usage_chunk(self, result: RunResult) -> dict[str, Any]:
        return self._chunk([], usage=self.usage(result), hypereyes=self.extra(result))


async def _stream(
    gateway: Gateway, key_id: str, completion: _Completion, usage: bool
) -> AsyncIterator[bytes]:
    yield sse.frame(None, completion.chunk({"role": "assistant", "content": ""}))
    run_id = completion.run_id
    async for event in sse.with_keepalive(gateway.events(key_id, run_id)):
        if isinstance(event, bytes):
            yield event
            continue
        text = steps.describe(event)
        if text:
            yield sse.frame(None, completion.chunk({"reasoning_content": text}))
    await gateway.release(key_id, run_id)
    try:
        result = _finished(await gateway.info(key_id, run_id))
    except ApiError as exc:  # the stream has begun: the error is its last event
        yield sse.frame(None, {"error": {"message": exc.message, "type": "server_error"}})
        yield sse.done()
        return
    content, finish = completion.answer(result)
    yield sse.frame(None, completion.chunk({"content": content}))
    yield sse.frame(None, completion.chunk({}, finish))
    if usage:
        yield sse.frame(None, completion.usage_chunk(result))
    yield sse.done()
