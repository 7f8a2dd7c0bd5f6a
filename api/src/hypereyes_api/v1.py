"""The gateway's public API models: `/v1/ask` and `/v1/runs`."""

from typing import Annotated, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

from hypereyes_api.runs import RunInfo, RunResult, TurnRecord
from hypereyes_api.runs import RunStatus as FinalStatus
from hypereyes_search.api import CacheControl

RunStatus = Literal["queued", "running"] | FinalStatus


class ImageInput(BaseModel):
    """One image: `url` (http or https; the gateway fetches it) or `data` (base64, or a
    `data:` URL)."""

    model_config = ConfigDict(extra="forbid")

    url: Annotated[str, Field(max_length=2048)] | None = None
    data: str | None = None

    @model_validator(mode="after")
    def _one_source(self) -> Self:
        if (self.url is None) == (self.data is None):
            raise ValueError("an image has exactly one of `url` and `data`")
        return self


class AskOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")

    max_turns: Annotated[int, Field(ge=1, le=50)] = 9
    max_tool_calls: Annotated[int, Field(ge=0, le=49)] = 8
    temperature: Annotated[float, Field(ge=0, le=2)] = 0.0
    seed: int | None = None
    search_cache: CacheControl | None = None
    """Record into or replay from an evaluation's own search cache (`hypereyes eval`)."""
    stream: bool = False
    include_trajectory: bool = False
    timeout_s: Annotated[float, Field(gt=0, le=3600)] = 300.0


class AskRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    question: str
    images: list[ImageInput] = Field(default_factory=list)
    session_id: str | None = None
    options: AskOptions = Field(default_factory=AskOptions)


class Usage(BaseModel):
    prompt_tokens: int
    completion_tokens: int
    total_tokens: int


class LatencyMs(BaseModel):
    total: float
    queue: float
    policy: float
    tools: float
    overhead: float


class AskResponse(BaseModel):
    """A run, finished or not (`answer`, `usage` and the rest come with the end)."""

    id: str
    session_id: str | None = None
    status: RunStatus
    question: str | None = None
    """As the client asked it."""
    answer: str | None = None
    error: str | None = None
    usage: Usage | None = None
    tool_rounds: int | None = None
    tool_invocations: int | None = None
    images: int | None = None
    latency_ms: LatencyMs | None = None
    trajectory: list[TurnRecord] | None = None

    @classmethod
    def of(cls, info: RunInfo, *, trajectory: bool = False) -> "AskResponse":
        session_id = info.request.metadata.get("session_id")
        response = cls(id=info.id, session_id=session_id, status=info.status, question=info.asked)
        if info.result is not None:
            response.finish(info.result, trajectory=trajectory)
        return response

    def finish(self, result: RunResult, *, trajectory: bool) -> None:
        latency = result.latency_ms
        self.answer, self.error = result.answer, result.error
        self.usage = Usage(
            prompt_tokens=result.usage.prompt_tokens,
            completion_tokens=result.usage.completion_tokens,
            total_tokens=result.usage.total_tokens,
        )
        self.tool_rounds, self.tool_invocations = result.tool_rounds, result.tool_invocations
        self.images = result.images
        self.latency_ms = LatencyMs(
            total=latency.total_ms,
            queue=latency.queue_ms,
            policy=latency.policy_ms,
            tools=latency.tools_ms,
            overhead=latency.overhead_ms,
        )
        self.trajectory = result.trajectory if trajectory else None


class StreamError(BaseModel):
    """The data of `stream.error`, the last event of a run's stream cut off before the run
    ended (the client read too slowly, or the store failed: `message` says to resume with
    `Last-Event-ID`; the run goes on), or whose run is gone."""

    message: str
    run_id: str


class RunListItem(BaseModel):
    """One of a key's recent runs, as `GET /v1/runs` lists it."""

    id: str
    status: RunStatus
    question: str
    """As the client asked it (at most 300 characters)."""
    session_id: str | None = None
    created_at: float
    finished_at: float | None = None
    """Unix times (seconds)."""
    answer: str | None = None
    error: str | None = None


class RunList(BaseModel):
    runs: list[RunListItem]
    """Newest first."""
