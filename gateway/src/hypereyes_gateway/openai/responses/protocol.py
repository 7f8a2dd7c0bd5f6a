"""OpenAI's Responses API as the gateway speaks it: the request it reads, the response
object and the stream's events it answers with, as the `openai` SDK's `client.responses`
expects them.

As for chat completions, what the agent can't honour (tools of the caller's, a JSON
output format, a stored prompt, a conversation object) is a 400 that names it, and any
other parameter it does not use is accepted, ignored and named in
`X-HyperEyes-Ignored-Params`.
"""

from typing import Annotated, Any, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from hypereyes.openai_chat import ImagePart, ImageURL, TextPart, omitted
from hypereyes_gateway.openai.chat.protocol import (
    MAX_MESSAGES,
    ChatRun,
    RequestMessage,
    Rules,
    ignored,
    off,
    refuse_unsupported,
    refused,
)

ResponseStatus = Literal["queued", "in_progress", "completed", "failed", "cancelled", "incomplete"]


def _text_format(value: Any) -> bool:
    return off(value) or value == {"format": {"type": "text"}}


REFUSED: Rules = {
    "tools": (off, "tool definitions (the agent's tools are its own)"),
    "tool_choice": (lambda v: off(v) or v in ("none", "auto"), "a tool choice"),
    "text": (_text_format, "output formats other than text (the agent answers in its words)"),
    "prompt": (off, "stored prompts"),
    "conversation": (off, "conversation objects (continue with `previous_response_id`)"),
}


# --------------------------------------------------------------------------- the request


class InputText(BaseModel):
    type: Literal["input_text", "output_text", "text"]
    text: str


class InputImage(BaseModel):
    type: Literal["input_image"]
    image_url: Annotated[str, Field(max_length=20_000_000)] | None = None
    file_id: str | None = None
    detail: str | None = None

    @model_validator(mode="after")
    def _by_url(self) -> Self:
        if self.image_url is None:
            raise refused(
                "input",
                "an `input_image` needs its `image_url` (a data URL, or an http(s) URL): "
                "files by `file_id` are not supported",
            )
        return self


Part = Annotated[InputText | InputImage, Field(discriminator="type")]


class InputMessage(BaseModel):
    """One message of `input` (its `id` and `status`, when a client sends them back, are
    not read)."""

    model_config = ConfigDict(extra="ignore")

    type: Literal["message"] = "message"
    role: Literal["user", "assistant", "system", "developer"]
    content: list[Part]

    @field_validator("content", mode="before")
    @classmethod
    def _text_alone(cls, value: Any) -> Any:
        # A string is the message's one text part: read as such, its errors name the parts.
        return [{"type": "input_text", "text": value}] if isinstance(value, str) else value

    def as_chat(self) -> RequestMessage:
        parts: list[TextPart | ImagePart] = []
        for part in self.content:
            if isinstance(part, InputText):
                parts.append(TextPart(type="text", text=part.text))
            else:
                parts.append(ImagePart(type="image_url", image_url=ImageURL(url=part.image_url)))
        return RequestMessage(role=self.role, content=parts)


class ResponseRequest(BaseModel):
    model_config = ConfigDict(extra="allow")

    model: str
    input: Annotated[list[InputMessage], Field(min_length=1, max_length=MAX_MESSAGES)]
    """A string is one user message; `reasoning` items (a previous output sent back) are
    skipped."""
    instructions: str | None = None
    """Read and not passed on, as a chat's system message: the policy keeps the system
    prompt it was trained with."""
    previous_response_id: str | None = None
    background: bool = False
    stream: bool = False
    max_output_tokens: Annotated[int, Field(ge=1)] | None = None
    temperature: Annotated[float, Field(ge=0, le=2)] | None = None
    top_p: Annotated[float, Field(gt=0, le=1)] | None = None
    seed: int | None = None

    @model_validator(mode="before")
    @classmethod
    def _refuse_unsupported(cls, data: Any) -> Any:
        refuse_unsupported(data, REFUSED)
        return data

    @field_validator("input", mode="before")
    @classmethod
    def _question_alone(cls, value: Any) -> Any:
        if isinstance(value, str):
            return [{"role": "user", "content": value}]
        if isinstance(value, list):  # a previous output sent back: its steps are not input
            return [v for v in value if not (isinstance(v, dict) and v.get("type") == "reasoning")]
        return value

    def messages(self) -> list[RequestMessage]:
        return [message.as_chat() for message in self.input]

    @property
    def ignored(self) -> list[str]:
        return ignored(self)


# --------------------------------------------------------------------------- the response


class SummaryText(BaseModel):
    type: Literal["summary_text"] = "summary_text"
    text: str


class ReasoningItem(BaseModel):
    """The agent's search steps, one summary part per step."""

    id: str
    type: Literal["reasoning"] = "reasoning"
    summary: list[SummaryText]
    status: Literal["in_progress", "completed"] = "completed"


class OutputText(BaseModel):
    type: Literal["output_text"] = "output_text"
    text: str
    annotations: list[Any] = Field(default_factory=list)


class MessageItem(BaseModel):
    id: str
    type: Literal["message"] = "message"
    role: Literal["assistant"] = "assistant"
    status: Literal["in_progress", "completed", "incomplete"]
    content: list[OutputText]


OutputItem = ReasoningItem | MessageItem


class InputTokensDetails(BaseModel):
    cached_tokens: int = 0
    cache_write_tokens: int = 0
    """Required by OpenAI's schema; vLLM reports the prefix cache's hits, not its writes."""


class OutputTokensDetails(BaseModel):
    reasoning_tokens: int = 0
    """The tokens of every turn but the last: the search steps."""


class ResponseUsage(BaseModel):
    input_tokens: int
    input_tokens_details: InputTokensDetails
    output_tokens: int
    output_tokens_details: OutputTokensDetails
    total_tokens: int


class ResponseError(BaseModel):
    code: str
    message: str


class IncompleteDetails(BaseModel):
    reason: Literal["max_output_tokens", "max_tool_calls"]
    """`max_tool_calls`: the run's budget of turns and tool calls ran out."""


class Response(BaseModel):
    id: str
    object: Literal["response"] = "response"
    created_at: float
    completed_at: float | None = None
    model: str
    status: ResponseStatus
    background: bool
    output: list[OutputItem]
    usage: ResponseUsage | None = None
    error: ResponseError | None = None
    incomplete_details: IncompleteDetails | None = None
    previous_response_id: str | None = None
    max_output_tokens: int | None = None
    temperature: float
    top_p: float
    instructions: None = None
    metadata: dict[str, str] = Field(default_factory=dict)
    parallel_tool_calls: bool = False
    tool_choice: Literal["none"] = "none"
    tools: list[Any] = Field(default_factory=list)
    hypereyes: ChatRun | None = omitted("The run behind the response, once it has ended.")


class InputItemList(BaseModel):
    object: Literal["list"] = "list"
    data: list[dict[str, Any]]
    first_id: str | None
    last_id: str | None
    has_more: bool = False


# --------------------------------------------------------------------------- the stream's events
# Each event's `data:`, its `type` also its `event:`; `sequence_number` counts from 0 (the
# stream resumes `starting_after` one). Documented in the OpenAPI document (`openapi.py`).


class ResponseStateEvent(BaseModel):
    """The response as it stands: `response.created` (queued), `response.in_progress` (its
    run started); the last event, as it ended: `response.completed`, `response.incomplete`
    or `response.failed` (failed, timed out or cancelled)."""

    type: Literal[
        "response.created",
        "response.in_progress",
        "response.completed",
        "response.incomplete",
        "response.failed",
    ]
    sequence_number: int
    response: Response


class ResponseOutputItemEvent(BaseModel):
    """An output item begun (`.added`, empty, `in_progress`) or finished (`.done`): the
    reasoning item of the search steps, then the answer's message."""

    type: Literal["response.output_item.added", "response.output_item.done"]
    sequence_number: int
    output_index: int
    item: OutputItem


class ResponseSummaryPartEvent(BaseModel):
    """One search step's summary part begun (`.added`, empty) or finished (`.done`)."""

    type: Literal["response.reasoning_summary_part.added", "response.reasoning_summary_part.done"]
    sequence_number: int
    item_id: str
    output_index: int
    summary_index: int
    part: SummaryText


class ResponseSummaryTextDelta(BaseModel):
    type: Literal["response.reasoning_summary_text.delta"]
    sequence_number: int
    item_id: str
    output_index: int
    summary_index: int
    delta: str


class ResponseSummaryTextDone(BaseModel):
    type: Literal["response.reasoning_summary_text.done"]
    sequence_number: int
    item_id: str
    output_index: int
    summary_index: int
    text: str


class ResponseContentPartEvent(BaseModel):
    """The answer's text part begun (`.added`, empty) or finished (`.done`)."""

    type: Literal["response.content_part.added", "response.content_part.done"]
    sequence_number: int
    item_id: str
    output_index: int
    content_index: int
    part: OutputText


class ResponseTextDelta(BaseModel):
    type: Literal["response.output_text.delta"]
    sequence_number: int
    item_id: str
    output_index: int
    content_index: int
    delta: str
    logprobs: list[Any]


class ResponseTextDone(BaseModel):
    type: Literal["response.output_text.done"]
    sequence_number: int
    item_id: str
    output_index: int
    content_index: int
    text: str
    logprobs: list[Any]


class ResponseErrorEvent(BaseModel):
    """The last event of a stream cut off (the response goes on: `message` says how to
    resume) or of one whose run is gone; numbered as the event before it."""

    type: Literal["error"]
    sequence_number: int
    code: str
    message: str
    param: None


RESPONSE_EVENTS: dict[str, type[BaseModel]] = {
    "response.created": ResponseStateEvent,
    "response.in_progress": ResponseStateEvent,
    "response.output_item.added": ResponseOutputItemEvent,
    "response.reasoning_summary_part.added": ResponseSummaryPartEvent,
    "response.reasoning_summary_text.delta": ResponseSummaryTextDelta,
    "response.reasoning_summary_text.done": ResponseSummaryTextDone,
    "response.reasoning_summary_part.done": ResponseSummaryPartEvent,
    "response.output_item.done": ResponseOutputItemEvent,
    "response.content_part.added": ResponseContentPartEvent,
    "response.output_text.delta": ResponseTextDelta,
    "response.output_text.done": ResponseTextDone,
    "response.content_part.done": ResponseContentPartEvent,
    "response.completed": ResponseStateEvent,
    "response.incomplete": ResponseStateEvent,
    "response.failed": ResponseStateEvent,
    "error": ResponseErrorEvent,
}
"""Each event of a response's stream (its `event:` and its data's `type`), in the order a
stream makes them, and its data's model."""
