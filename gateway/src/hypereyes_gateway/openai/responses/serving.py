"""A run as an OpenAI response: the object at any point of the run, and the events of its
stream, numbered the same on every replay so that a stream resumes after any of them.

A response is its run: `resp_<hex>` is `run_<hex>`, what it was asked with beyond the run's
own options is kept in the run's metadata, and its status is the run's, mapped honestly
(`queued`, `in_progress`, `completed`; `incomplete` when the agent's budget or
`max_output_tokens` cut the answer; `failed` for a failed or timed-out run; `cancelled`).
The search steps are one `reasoning` item, a summary part per step; the answer is the
`message` item's `output_text`.
"""

from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel
from redis.exceptions import RedisError

from hypereyes_api.events import RunEvent, RunStarted
from hypereyes_api.runs import RunInfo, RunResult
from hypereyes_gateway import sse, steps
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.openai.chat.serving import CHARS_PER_TOKEN
from hypereyes_gateway.openai.responses.protocol import (
    IncompleteDetails,
    InputTokensDetails,
    MessageItem,
    OutputItem,
    OutputText,
    OutputTokensDetails,
    ReasoningItem,
    Response,
    ResponseError,
    ResponseStatus,
    ResponseUsage,
    SummaryText,
)
from hypereyes_gateway.openai.served import cut_off, run_summary
from hypereyes_orchestrator.client import TooSlow

STATUSES: dict[str, ResponseStatus] = {
    "queued": "queued",
    "running": "in_progress",
    "completed": "completed",
    "budget_exhausted": "incomplete",
    "failed": "failed",
    "timeout": "failed",
    "cancelled": "cancelled",
}
PREFIX = "resp_"


def response_id(run_id: str) -> str:
    return PREFIX + run_id.removeprefix("run_")


def run_id_of(response_id: str) -> str:
    if not response_id.startswith(PREFIX) or len(response_id) > 100:
        raise ApiError(404, f"no response {response_id[:100]!r}: its id starts with `resp_`")
    return "run_" + response_id.removeprefix(PREFIX)


@dataclass(frozen=True)
class Asked:
    """What a response was asked with beyond its run's options, kept in the run's metadata."""

    background: bool = False
    previous_response_id: str | None = None
    max_output_tokens: int | None = None

    def tags(self) -> dict[str, str]:
        tags = {"background": str(self.background).lower()}
        if self.previous_response_id is not None:
            tags["previous_response_id"] = self.previous_response_id
        if self.max_output_tokens is not None:
            tags["max_output_tokens"] = str(self.max_output_tokens)
        return tags

    @classmethod
    def of(cls, metadata: dict[str, str]) -> "Asked":
        cap = metadata.get("max_output_tokens")
        return cls(
            background=metadata.get("background") == "true",
            previous_response_id=metadata.get("previous_response_id"),
            max_output_tokens=int(cap) if cap else None,
        )


class RunResponse:
    """The response of one run, by the model `model`."""

    def __init__(self, info: RunInfo, model: str) -> None:
        self.info = info
        self.model = model
        self.id = response_id(info.id)
        self.asked = Asked.of(info.request.metadata)
        hex_id = info.id.removeprefix("run_")
        self.reasoning_id, self.message_id = f"rs_{hex_id}", f"msg_{hex_id}"

    def answer(self) -> tuple[str, bool]:
        """The answer's text, and whether `max_output_tokens` cut it."""
        result = self.info.result
        text = (result.answer or "") if result else ""
        cap = self.asked.max_output_tokens
        if cap is not None and len(text) > cap * CHARS_PER_TOKEN:
            return text[: cap * CHARS_PER_TOKEN], True
        return text, False

    def status(self) -> ResponseStatus:
        status = STATUSES[self.info.status]
        if status == "completed" and self.answer()[1]:
            return "incomplete"
        return status

    def reasoning(self, steps: list[str], *, done: bool = True) -> ReasoningItem:
        return ReasoningItem(
            id=self.reasoning_id,
            summary=[SummaryText(text=step) for step in steps],
            status="completed" if done else "in_progress",
        )

    def message(self, *, done: bool = True) -> MessageItem:
        text, cut = self.answer()
        if not done:
            return MessageItem(id=self.message_id, status="in_progress", content=[])
        status = "incomplete" if cut else "completed"
        return MessageItem(id=self.message_id, status=status, content=[OutputText(text=text)])

    def output(self, steps: list[str] | None) -> list[OutputItem]:
        """The finished run's items: its steps (a reasoning item, once it started), then
        its answer (if any)."""
        started = self.info.started_at is not None  # as the stream has it: once started
        items: list[OutputItem] = [self.reasoning(steps or [])] if started else []
        result = self.info.result
        if result is not None and result.answer:
            items.append(self.message())
        return items

    def object(
        self, steps: list[str] | None = None, *, status: ResponseStatus | None = None
    ) -> Response:
        """The response as it stands (`status` overrides the run's, for a stream's snapshots
        taken before its end); `steps`: the search steps, once the run has ended."""
        info, result = self.info, self.info.result
        ended = result is not None and status is None
        options = info.request.options
        return Response(
            id=self.id,
            created_at=info.created_at,
            completed_at=info.finished_at if ended else None,
            model=self.model,
            status=status or self.status(),
            background=self.asked.background,
            output=self.output(steps) if ended else [],
            usage=_usage(result) if ended and result else None,
            error=_error(result) if ended and result else None,
            incomplete_details=self._incomplete() if ended else None,
            previous_response_id=self.asked.previous_response_id,
            max_output_tokens=self.asked.max_output_tokens,
            temperature=options.temperature,
            top_p=options.top_p,
            hypereyes=run_summary(info.id, result) if ended and result else None,
        )

    def _incomplete(self) -> IncompleteDetails | None:
        if self.info.status == "budget_exhausted":
            return IncompleteDetails(reason="max_tool_calls")
        if self.status() == "incomplete":
            return IncompleteDetails(reason="max_output_tokens")
        return None


class EventLog:
    """A stream's events, numbered from 0 in the order they are made: the same run makes
    the same events with the same numbers, so a stream resumed `starting_after` N makes
    them all again and sends those past N."""

    def __init__(self, starting_after: int = -1) -> None:
        self._next = 0
        self._after = starting_after

    @property
    def last(self) -> int:
        """The number of the last event made (-1 before the first)."""
        return self._next - 1

    def __call__(self, type: str, **fields: Any) -> bytes | None:
        number = self._next
        self._next += 1
        if number <= self._after:
            return None
        body = {"type": type, "sequence_number": number, **fields}
        return sse.frame(type, body)

    def error(self, message: str) -> bytes:
        """A stream's last event when it is cut off: numbered as the event before it, so
        that resuming after it misses none of the response's own."""
        body = {"type": "error", "sequence_number": max(self.last, 0), "code": "server_error"}
        return sse.frame("error", body | {"message": message, "param": None})


def _usage(result: RunResult) -> ResponseUsage:
    cached = sum(turn.cached_prompt_tokens or 0 for turn in result.trajectory)
    steps = sum(turn.completion_tokens for turn in result.trajectory if turn.kind != "answer")
    usage = result.usage
    return ResponseUsage(
        input_tokens=usage.prompt_tokens,
        input_tokens_details=InputTokensDetails(cached_tokens=cached),
        output_tokens=usage.completion_tokens,
        output_tokens_details=OutputTokensDetails(reasoning_tokens=steps),
        total_tokens=usage.total_tokens,
    )


def _error(result: RunResult) -> ResponseError | None:
    if result.status == "failed":
        return ResponseError(code="server_error", message=result.error or "the run failed")
    if result.status == "timeout":
        return ResponseError(code="timeout", message=result.error or "the run timed out")
    return None


FINAL_EVENTS = {
    "completed": "response.completed",
    "incomplete": "response.incomplete",
    "failed": "response.failed",
    "cancelled": "response.failed",  # the Responses stream has no event of its own for it
}


async def response_events(
    run_id: str,
    model: str,
    events: AsyncIterator[RunEvent | bytes],
    info: Callable[[], Awaitable[RunInfo]],
    starting_after: int = -1,
) -> AsyncIterator[bytes]:
    """The Responses stream of a run, each event numbered (`EventLog`: those up to
    `starting_after` skipped, for a client resuming), from its events (keep-alive bytes
    passed on) and `info` (the run as it stands, read as the stream begins and once the
    run has ended). A stream cut off ends with an `error` event that says how to resume."""
    log = EventLog(starting_after)
    try:
        async for frame in _events(log, model, events, info):
            if frame is not None:
                yield frame
    except (TooSlow, RedisError, ApiError) as exc:  # begun: the error is its last event
        yield log.error(cut_off_response(run_id, log.last, exc))


async def _events(
    log: EventLog,
    model: str,
    events: AsyncIterator[RunEvent | bytes],
    info: Callable[[], Awaitable[RunInfo]],
) -> AsyncIterator[bytes | None]:
    """The response's events in order, each numbered as it is made (`log`)."""
    view = RunResponse(await info(), model)
    yield log("response.created", response=_dump(view.object(status="queued")))
    started, found = False, list[str]()
    async for event in events:
        if isinstance(event, bytes):
            yield event
            continue
        if isinstance(event.data, RunStarted) and not started:
            started = True
            yield log("response.in_progress", response=_dump(view.object(status="in_progress")))
            reasoning = _dump(view.reasoning([], done=False))
            yield log("response.output_item.added", output_index=0, item=reasoning)
        text = steps.describe(event)
        if text and started:
            for frame in _step(log, view.reasoning_id, len(found), text):
                yield frame
            found.append(text)
    view = RunResponse(await info(), model)
    index = 0
    if started:
        yield log("response.output_item.done", output_index=0, item=_dump(view.reasoning(found)))
        index = 1
    text, _ = view.answer()
    if text:
        for frame in _answer(log, view, index, text):
            yield frame
    final = FINAL_EVENTS.get(view.status(), "response.completed")
    yield log(final, response=_dump(view.object(found)))


def cut_off_response(run_id: str, last: int, exc: Exception) -> str:
    if isinstance(exc, ApiError):  # the run is gone: nothing to resume
        return exc.message
    response_id = "resp_" + run_id.removeprefix("run_")
    return (
        f"{cut_off(run_id, exc).split(';')[0]}; the response goes on: resume with "
        f"GET /v1/responses/{response_id}?stream=true&starting_after={last}"
    )


def _step(log: EventLog, item: str, number: int, text: str) -> list[bytes | None]:
    at = {"item_id": item, "output_index": 0, "summary_index": number}
    return [
        log("response.reasoning_summary_part.added", **at, part=_summary("")),
        log("response.reasoning_summary_text.delta", **at, delta=text),
        log("response.reasoning_summary_text.done", **at, text=text),
        log("response.reasoning_summary_part.done", **at, part=_summary(text)),
    ]


def _summary(text: str) -> dict[str, str]:
    return {"type": "summary_text", "text": text}


def _answer(log: EventLog, view: RunResponse, index: int, text: str) -> list[bytes | None]:
    at = {"item_id": view.message_id, "output_index": index, "content_index": 0}
    empty = {"type": "output_text", "text": "", "annotations": []}
    return [
        log("response.output_item.added", output_index=index, item=_dump(view.message(done=False))),
        log("response.content_part.added", **at, part=empty),
        log("response.output_text.delta", **at, delta=text, logprobs=[]),
        log("response.output_text.done", **at, text=text, logprobs=[]),
        log("response.content_part.done", **at, part={**empty, "text": text}),
        log("response.output_item.done", output_index=index, item=_dump(view.message())),
    ]


def _dump(model: BaseModel) -> dict[str, object]:
    return model.model_dump(mode="json", exclude_none=True)
