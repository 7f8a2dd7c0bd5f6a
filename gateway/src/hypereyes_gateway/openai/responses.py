"""A run as an OpenAI response: the object at any point of the run, and the events of its
stream, numbered the same on every replay so that a stream resumes after any of them.

A response is its run: `resp_<hex>` is `run_<hex>`, what it was asked with beyond the run's
own options is kept in the run's metadata, and its status is the run's, mapped honestly
(`queued`, `in_progress`, `completed`; `incomplete` when the agent's budget or
`max_output_tokens` cut the answer; `failed` for a failed or timed-out run; `cancelled`).
The search steps are one `reasoning` item, a summary part per step; the answer is the
`message` item's `output_text`.
"""

from dataclasses import dataclass
from typing import Any

from hypereyes_api.runs import RunInfo, RunResult
from hypereyes_gateway import sse
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.openai.completion import CHARS_PER_TOKEN
from hypereyes_gateway.openai.responses_protocol import (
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
from hypereyes_gateway.openai.served import run_summary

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
