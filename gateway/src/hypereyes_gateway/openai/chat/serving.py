"""A run as a chat completion, whole or in chunks made from its events (`chunks`): the
answer is the assistant's `content`, the search steps its `reasoning_content` (streamed as
deltas, as vLLM and DeepSeek do), `usage` counts every turn and `hypereyes` names the run.
Nothing here speaks HTTP: the router hands it the run's events."""

from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Literal

from redis.exceptions import RedisError

from hypereyes.openai_chat import (
    AssistantMessage,
    Choice,
    ChunkChoice,
    CompletionUsage,
    Delta,
    OpenAIError,
    OpenAIErrorResponse,
    now,
)
from hypereyes_api.events import RunEvent
from hypereyes_api.runs import RunInfo, RunResult
from hypereyes_gateway import sse, steps
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.openai.chat.protocol import ChatRun, Chunk, Completion
from hypereyes_gateway.openai.served import cut_off, run_summary
from hypereyes_orchestrator.client import TooSlow

CHARS_PER_TOKEN = 4
"""`max_tokens` caps the answer at about this many characters per token."""
FinishReason = Literal["stop", "length"]


def finished(info: RunInfo) -> RunResult:
    """The run's result; a 502 or 504 for a run that ended without an answer."""
    result = info.result
    if result is None:  # a finished run always has one; an expired one doesn't
        raise ApiError(502, f"the run {info.id} has no result")
    if result.status in ("failed", "cancelled"):
        raise ApiError(502, f"the run {result.status}: {result.error} (run {info.id})")
    if result.status == "timeout":
        raise ApiError(504, f"the run timed out: {result.error} (run {info.id})")
    return result


class RunCompletion:
    """The completion of one run, by the model `model`, its answer capped at `cap` tokens."""

    def __init__(self, run_id: str, model: str, cap: int | None) -> None:
        self.run_id = run_id
        self.id = f"chatcmpl-{run_id.removeprefix('run_')}"
        self.model = model
        self.created = now()
        self.cap = cap

    def answer(self, result: RunResult) -> tuple[str, FinishReason]:
        """The content and the finish reason: `length` when capped or out of budget."""
        text = result.answer or ""
        if result.status == "budget_exhausted":
            return text, "length"
        if self.cap is not None and len(text) > self.cap * CHARS_PER_TOKEN:
            return text[: self.cap * CHARS_PER_TOKEN], "length"
        return text, "stop"

    def response(self, result: RunResult, reasoning: str) -> Completion:
        content, finish = self.answer(result)
        message = AssistantMessage(content=content, reasoning_content=reasoning)
        return Completion(
            id=self.id,
            created=self.created,
            model=self.model,
            choices=[Choice(message=message, finish_reason=finish)],
            usage=_usage(result),
            hypereyes=self._summary(result),
        )

    def chunk(self, delta: Delta, finish: FinishReason | None = None) -> Chunk:
        return self._chunk([ChunkChoice(delta=delta, finish_reason=finish)])

    def usage_chunk(self, result: RunResult) -> Chunk:
        """The last chunk (with `stream_options.include_usage`): no choice, the usage."""
        return self._chunk([], usage=_usage(result), hypereyes=self._summary(result))

    def _chunk(
        self,
        choices: list[ChunkChoice],
        usage: CompletionUsage | None = None,
        hypereyes: ChatRun | None = None,
    ) -> Chunk:
        return Chunk(
            id=self.id,
            created=self.created,
            model=self.model,
            choices=choices,
            usage=usage,
            hypereyes=hypereyes,
        )

    def _summary(self, result: RunResult) -> ChatRun:
        return run_summary(self.run_id, result)


def _usage(result: RunResult) -> CompletionUsage:
    return CompletionUsage.count(result.usage.prompt_tokens, result.usage.completion_tokens)


async def chunks(
    completion: RunCompletion,
    events: AsyncIterator[RunEvent | bytes],
    info: Callable[[], Awaitable[RunInfo]],
    usage: bool,
) -> AsyncIterator[bytes]:
    """The completion's SSE frames from the run's events (keep-alive bytes passed on): the
    role, each search step as `reasoning_content`, then (from `info`, the run once ended)
    the answer, the finish reason, the usage when asked, `[DONE]`. A stream cut off (read
    too slowly, the store failing, the run lost) ends with an error chunk and `[DONE]`."""
    yield _frame(completion.chunk(Delta(role="assistant", content="")))
    run_id = completion.run_id
    try:
        async for event in events:
            if isinstance(event, bytes):
                yield event
                continue
            text = steps.describe(event)
            if text:
                yield _frame(completion.chunk(Delta(reasoning_content=text)))
    except (TooSlow, RedisError, ApiError) as exc:  # begun: the error is its last event
        error = OpenAIError(message=cut_off(run_id, exc), type="server_error")
        yield _frame(OpenAIErrorResponse(error=error), exclude_none=True)
        yield sse.done()
        return
    try:
        result = finished(await info())
    except ApiError as exc:  # the stream has begun: the error is its last event
        error = OpenAIError(message=exc.message, type="server_error")
        yield _frame(OpenAIErrorResponse(error=error), exclude_none=True)
        yield sse.done()
        return
    content, finish = completion.answer(result)
    yield _frame(completion.chunk(Delta(content=content)))
    yield _frame(completion.chunk(Delta(), finish))
    if usage:
        yield _frame(completion.usage_chunk(result))
    yield sse.done()


def _frame(data: Chunk | OpenAIErrorResponse, *, exclude_none: bool = False) -> bytes:
    return sse.frame(None, data.model_dump(mode="json", exclude_none=exclude_none))
