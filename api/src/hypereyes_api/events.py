"""A run's events: its public record, one typed model per kind, told apart by `type`.

The engine emits them, the worker appends them to the run's event stream, the gateway
streams them as Server-Sent Events, and `hypereyes ask` and the run viewer draw them.
They carry what a client shows without re-parsing the model's text: the parsed tool
calls, each region's box and new image id, each region's and query's results, the
answer, the cost. This module is the only place their shapes are defined.

    async for event in client.events(run_id):
        match event.data:
            case ToolStarted(regions=regions) if regions:
                ...
            case RunFinished(answer=answer):
                ...
"""

import re
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, Field, TypeAdapter

from hypereyes_api.runs import RunSummary
from hypereyes_search.api import SearchItem


class RunStarted(BaseModel):
    """A worker started (or, after a worker died, resumed) the run."""

    type: Literal["run.started"] = "run.started"
    attempt: int
    """1 on the first start; more means a worker died (or stalled) during the run."""
    worker: str
    turn: int
    """The turn it starts from: 0, or the one after the last checkpoint."""


class TurnStarted(BaseModel):
    type: Literal["turn.started"] = "turn.started"
    turn: int


class ToolCall(BaseModel):
    """One `<tool_call>` as parsed from the model's output."""

    name: str
    arguments: dict[str, Any]


class ModelOutput(BaseModel):
    """The policy's turn, as generated and as parsed."""

    type: Literal["model.output"] = "model.output"
    turn: int
    text: str
    """The raw text, as generated."""
    kind: Literal["answer", "tool_calls", "malformed"]
    reason: str | None = None
    """The `<reason>` block's text."""
    tool_calls: list[ToolCall] = Field(default_factory=list)
    answer: str | None = None
    problems: list[str] = Field(default_factory=list)
    """Why a malformed turn could not be read (the model is told, once)."""
    finish_reason: str
    prompt_tokens: int
    completion_tokens: int
    cached_prompt_tokens: int | None = None


class Region(BaseModel):
    """One box of an `image_search` call, and the image id its crop takes."""

    image_id: str
    """The new id (`img_N`): a box that can't be cropped takes one too."""
    box: list[float] | None
    """The normalised box `[x1, y1, x2, y2]`, each clamped to [0, 1]; None when the
    box could not be read."""
    error: str | None = None
    """Why no crop was cut (the box is unreadable, empty, or over the call's limit)."""
    attached: bool = False
    """Whether the crop is shown to the model (the run's image limit can stop it)."""


class ToolStarted(BaseModel):
    """One tool call of a turn, planned: what it searches. The calls of a turn run at
    once, in one batch."""

    type: Literal["tool.started"] = "tool.started"
    turn: int
    call: int
    """The call's position in the turn."""
    name: str
    arguments: dict[str, Any]
    image_id: str | None = None
    """`image_search`: the image searched (its regions, or the whole of it)."""
    regions: list[Region] | None = None
    """`image_search` with `area`: one per box."""
    queries: list[str] | None = None
    """`text_search`: the queries."""
    error: str | None = None
    """The call can't run: an unknown tool or image id."""


class SearchOutcome(BaseModel):
    """What one region or query found."""

    target: str
    """The image id, or the query."""
    results: list[SearchItem] = Field(default_factory=list)
    cached: bool = False
    error: str | None = None


class ToolFinished(BaseModel):
    type: Literal["tool.finished"] = "tool.finished"
    turn: int
    call: int
    name: str
    searches: list[SearchOutcome]
    """One per region or query searched, in order."""
    content: str
    """What the policy was shown for this call."""
    ms: float
    """The whole round's time: a turn's calls are searched together."""


class Answer(BaseModel):
    type: Literal["answer"] = "answer"
    turn: int
    answer: str


class RunError(BaseModel):
    """The run failed or timed out; `run.finished` follows."""

    type: Literal["error"] = "error"
    status: Literal["failed", "timeout"]
    message: str


class RunFinished(RunSummary):
    """The last event of every run: its result, without the trajectory (read the run)."""

    type: Literal["run.finished"] = "run.finished"


Event = Annotated[
    RunStarted
    | TurnStarted
    | ModelOutput
    | ToolStarted
    | ToolFinished
    | Answer
    | RunError
    | RunFinished,
    Field(discriminator="type"),
]
EVENT: TypeAdapter[Event] = TypeAdapter(Event)
EventType = Literal[
    "run.started",
    "turn.started",
    "model.output",
    "tool.started",
    "tool.finished",
    "answer",
    "error",
    "run.finished",
]


_EVENT_ID = re.compile(r"\d{1,20}(-\d{1,20})?")
_MAX_ID_PART = 2**64 - 1


def is_event_id(value: str) -> bool:
    """Whether `value` is a stream id Redis takes: `ms` or `ms-seq`, each at most 2^64 - 1."""
    return _EVENT_ID.fullmatch(value) is not None and all(
        int(part) <= _MAX_ID_PART for part in value.split("-")
    )


def _event_id(value: str) -> str:
    if not is_event_id(value):
        raise ValueError("an event id is `ms` or `ms-seq` (each at most 2^64 - 1), as sent")
    return value


EventId = Annotated[str, AfterValidator(_event_id)]
"""An event's stream id, as a reader gives it back (`Last-Event-ID`, `?after=`)."""


class RunEvent(BaseModel):
    """An event as read from a run's stream: its stream id, and the event."""

    id: str
    """The event's stream id: read on from it (`Last-Event-ID`) to continue where a
    reader left off."""
    data: Event

    @property
    def type(self) -> EventType:
        return self.data.type


EVENT_MODELS: dict[EventType, type[BaseModel]] = {
    "run.started": RunStarted,
    "turn.started": TurnStarted,
    "model.output": ModelOutput,
    "tool.started": ToolStarted,
    "tool.finished": ToolFinished,
    "answer": Answer,
    "error": RunError,
    "run.finished": RunFinished,
}
"""Each event type's model, for documents (the gateway's OpenAPI) and readers."""
