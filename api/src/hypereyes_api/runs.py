"""What the orchestrator's API speaks: a run's request and options, its state and its
result with the full trajectory. The run's events are in `events`."""

from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, computed_field

from hypereyes.protocol.observations import ProfileName
from hypereyes.protocol.prompts import SystemPrompt
from hypereyes_search.api import CacheControl

RunStatus = Literal["completed", "budget_exhausted", "failed", "cancelled", "timeout"]
FINAL_STATUSES: frozenset[str] = frozenset(get_args(RunStatus))


class RunOptions(BaseModel):
    """Defaults are the paper's online budgets; evaluation uses 19 turns / 18 tool calls."""

    model_config = ConfigDict(extra="forbid")

    max_turns: Annotated[int, Field(ge=1, le=50)] = 9
    max_tool_calls: Annotated[int, Field(ge=0, le=49)] = 8
    max_images: Annotated[int, Field(ge=1, le=50)] = 50
    max_context_tokens: Annotated[int, Field(ge=1024, le=1_000_000)] = 38_000
    """When the next turn might not fit, the policy is told to answer now."""
    temperature: Annotated[float, Field(ge=0, le=2)] = 0.0
    top_p: Annotated[float, Field(gt=0, le=1)] = 1.0
    seed: int | None = None
    max_tokens_per_turn: Annotated[int, Field(ge=1, le=32_768)] = 2048
    timeout_s: Annotated[float, Field(gt=0, le=3600)] = 300.0
    top_k: Annotated[int, Field(ge=1, le=10)] = 3
    profile: ProfileName = "hypereyes"
    system_prompt: SystemPrompt = "ugs"
    search_cache: CacheControl | None = None
    """Record into or replay from an evaluation's own search cache (`hypereyes eval`)."""


class Usage(BaseModel):
    prompt_tokens: int = 0
    completion_tokens: int = 0

    @computed_field  # type: ignore[prop-decorator]
    @property
    def total_tokens(self) -> int:
        return self.prompt_tokens + self.completion_tokens


class SearchRecord(BaseModel):
    """One searched region or query of a tool call, summarised."""

    target: str
    """The image id, or the query."""
    items: int
    cached: bool = False
    error: str | None = None


class ToolRecord(BaseModel):
    name: str
    arguments: dict[str, Any]
    searches: list[SearchRecord] = Field(default_factory=list)
    content: str
    """What the policy was shown for this call."""


class TurnRecord(BaseModel):
    index: int
    raw: str
    """The policy's text, as generated."""
    kind: Literal["answer", "tool_calls", "malformed"]
    problems: list[str] = Field(default_factory=list)
    tools: list[ToolRecord] = Field(default_factory=list)
    prompt_tokens: int
    completion_tokens: int
    cached_prompt_tokens: int | None = None
    """Of the prompt, tokens from the policy's prefix cache, when it says (vLLM does)."""
    finish_reason: str
    policy_ms: float
    tools_ms: float = 0.0
    observation: str | None = None
    """The text of the user message that answered this turn (tool results, or the repair)."""
    attached: list[str] = Field(default_factory=list)
    """Image ids attached to that message, in order."""


class Latency(BaseModel):
    total_ms: float
    """Queue wait plus run time."""
    queue_ms: float = 0.0
    policy_ms: float
    tools_ms: float
    overhead_ms: float


class RunSummary(BaseModel):
    """How a run ended and what it cost: its result without the trajectory."""

    status: RunStatus
    answer: str | None = None
    error: str | None = None
    usage: Usage
    tool_rounds: int
    """t_c: turns that called a tool."""
    tool_invocations: int
    """t_s: regions plus queries searched."""
    images: int
    """Images attached to the conversation (input and crops)."""
    latency_ms: Latency


class RunResult(RunSummary):
    trajectory: list[TurnRecord]
    messages: list[dict[str, Any]] = Field(exclude=True, default_factory=list)
    """The conversation as sent to the policy (images as data URLs); not serialised."""

    @classmethod
    def empty(cls, status: RunStatus, error: str, *, queue_s: float = 0.0) -> "RunResult":
        """The result of a run that ended before its first turn."""
        queue_ms = round(queue_s * 1000, 3)
        return cls(
            status=status,
            error=error,
            usage=Usage(),
            tool_rounds=0,
            tool_invocations=0,
            images=0,
            latency_ms=Latency(
                total_ms=queue_ms, queue_ms=queue_ms, policy_ms=0, tools_ms=0, overhead_ms=0
            ),
            trajectory=[],
        )


class RunRequest(BaseModel):
    """What a submitted run asks; its images are in the image store, by sha256."""

    question: Annotated[str, Field(min_length=1)]
    images: list[Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]] = Field(default_factory=list)
    options: RunOptions = Field(default_factory=RunOptions)
    metadata: dict[str, str] = Field(default_factory=dict)
    """The submitter's own tags (a key id, a session id), returned with the run's state."""


class RunInfo(BaseModel):
    """A run as a client sees it: queued, running, or finished with its result."""

    id: str
    status: Literal["queued", "running"] | RunStatus
    request: RunRequest
    attempts: int
    """Starts by a worker, hand-overs on shutdown not counted: more than one means a
    worker died (or stalled) during the run."""
    turns: int
    """Turns done, as of the last checkpoint (or the end)."""
    created_at: float
    started_at: float | None = None
    finished_at: float | None = None
    """Unix times (seconds) by the Redis server's clock."""
    cancel_requested: bool = False
    result: RunResult | None = None

    @property
    def asked(self) -> str:
        """The question as its client asked it: the gateway keeps it in the metadata
        (`question`) when the run asks it with a session's earlier exchanges."""
        return self.request.metadata.get("question", self.request.question)
