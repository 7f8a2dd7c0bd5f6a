"""Configuration of the orchestrator (environment variables)."""

from typing import Annotated, Literal, Self

from pydantic import Field, model_validator

from hypereyes.settings import ServiceSettings
from hypereyes_orchestrator.store import RUN_TTL_S


class RunStoreSettings(ServiceSettings):
    """What every user of the run store shares: the workers and the submitters (gateway)."""

    ORCH_RUN_TTL_S: Annotated[int, Field(ge=60)] = Field(
        RUN_TTL_S, description="How long a run, its events and its images are kept."
    )


class OrchestratorSettings(RunStoreSettings):
    PORT: Annotated[int, Field(ge=1, le=65535)] = 8091
    POLICY_URL: str = Field(
        "http://127.0.0.1:8000/v1", description="OpenAI-compatible base URL of the policy."
    )
    POLICY_MODEL: str = Field(
        "hypereyes-policy-sim", description="Model name sent to the policy server."
    )
    POLICY_TIMEOUT_S: Annotated[float, Field(gt=0)] = Field(
        120.0, description="Timeout of one policy call."
    )
    POLICY_RETRY_S: Annotated[float, Field(ge=0, le=3600)] = Field(
        60.0,
        description="How long a policy call is tried again on 429, 5xx, timeouts and "
        "connection errors (the policy restarting, or shedding load) before its run fails; "
        "0: never. The run's own timeout still holds.",
    )
    POLICY_BACKOFF_S: Annotated[float, Field(gt=0)] = Field(
        0.5, description="First policy retry's backoff; doubles, with full jitter."
    )
    POLICY_MAX_CONNECTIONS: Annotated[int, Field(ge=1, le=4096)] = Field(
        256,
        description="Policy calls one worker has in flight at once (its connections to the "
        "policy server); the rest of its runs' turns wait for one.",
    )
    POLICY_MEDIA_BY_UUID: bool = Field(
        True,
        description="Send an image's bytes to the policy once per run, the turns after by "
        "its uuid alone (vLLM's multimodal cache); an image vLLM no longer holds is resent.",
    )
    SEARCH_URL: str = Field("http://127.0.0.1:8090", description="The search adapter's URL.")
    POLICY_CONSTRAINED_DECODING: Literal["off", "actions"] = Field(
        "off",
        description="`actions`: vLLM's structured outputs hold each turn to the action "
        "grammar (the last turn to an answer).",
    )
    POLICY_CONSTRAINED_MAX_CHARS: Annotated[int, Field(ge=16, le=100_000)] = Field(
        2000, description="With constrained decoding: the longest reasoning or answer."
    )
    ORCH_CONCURRENCY: Annotated[int, Field(ge=1, le=1024)] = Field(
        32, description="Runs one worker executes at once."
    )
    ORCH_VISIBILITY_TIMEOUT_S: Annotated[float, Field(ge=1)] = Field(
        30.0,
        description="A run whose worker stopped renewing it this long is reclaimed by another.",
    )
    ORCH_HEARTBEAT_S: Annotated[float, Field(gt=0)] = Field(
        1.0,
        description="How often a worker renews its runs, reads cancellations and reclaims "
        "abandoned runs; under a third of the visibility timeout.",
    )
    ORCH_MAX_ATTEMPTS: Annotated[int, Field(ge=1, le=100)] = Field(
        3,
        description="Attempts at one turn of a run before it fails as one no worker can "
        "finish: each a take-over after its worker stopped (or failed in its task for it) "
        "with the turn not done. A worker that was only paused takes its take-over back.",
    )
    ORCH_DRAIN_TIMEOUT_S: Annotated[float, Field(ge=0)] = Field(
        30.0,
        description="On shutdown, how long running runs may finish before they are handed "
        "to another worker.",
    )
    ORCH_WORKER_NAME: str | None = Field(
        None, description="This worker's consumer name (default: host, pid and a random tag)."
    )

    @model_validator(mode="after")
    def _heartbeat_within_timeout(self) -> Self:
        if self.ORCH_HEARTBEAT_S * 3 > self.ORCH_VISIBILITY_TIMEOUT_S:
            raise ValueError(
                "ORCH_HEARTBEAT_S must be at most a third of ORCH_VISIBILITY_TIMEOUT_S, "
                "or live runs would be reclaimed"
            )
        return self
