"""Configuration of the policy simulator (environment variables). Latencies default to 0."""

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, model_validator

from hypereyes.settings import ServiceSettings

Rate = Annotated[float, Field(ge=0, le=1)]
NonNegative = Annotated[float, Field(ge=0)]


class SimSettings(ServiceSettings):
    PORT: Annotated[int, Field(ge=1, le=65535)] = 8000
    SIM_POLICY: Literal["heuristic", "script"] = Field(
        "heuristic", description="`heuristic` (model-free, real fan-out) or `script`."
    )
    SIM_SCRIPT: Path | None = Field(
        None,
        description="JSONL of `{question, turns}` replayed for its questions (the `script` "
        "policy: only those; beside `heuristic`: the heuristic answers the others).",
    )
    SIM_SERVED_MODEL: str = Field(
        "hypereyes-policy-sim", description="The model id it serves (ask for it as POLICY_MODEL)."
    )
    SIM_MAX_MODEL_LEN: Annotated[int, Field(ge=1)] = Field(
        38_000, description="Context length: longer prompts get a 400, as from vLLM."
    )
    SIM_MM_CACHE_MB: NonNegative = Field(
        1024.0,
        description="The multimodal cache: images sent with a uuid are kept (this many MB of "
        "data URLs), so later parts may name them by uuid alone, as vLLM's processor cache "
        "allows; 0 keeps none.",
    )
    SIM_TTFT_MS: NonNegative = Field(0.0, description="Time to first token, before prefill.")
    SIM_PREFILL_MS_PER_1K: NonNegative = Field(0.0, description="Prefill per 1,000 prompt tokens.")
    SIM_ITL_MS: NonNegative = Field(0.0, description="Delay per output token after the first.")
    SIM_REASONING_TOKENS: Annotated[int, Field(ge=0)] = Field(
        0,
        description="Hidden tokens each turn generates before its text, as a reasoning "
        "model's would: timed at SIM_ITL_MS each and counted in `completion_tokens`, not sent.",
    )
    SIM_JITTER: Rate = Field(0.0, description="Latencies vary uniformly by ± this fraction.")
    SIM_CONCURRENCY_SLOWDOWN: NonNegative = Field(
        0.0, description="Latencies grow by this fraction per other request running."
    )
    SIM_ERROR_RATE: Rate = Field(0.0, description="Share of requests answered with an error.")
    SIM_ERROR_STATUS: Annotated[int, Field(ge=400, le=599)] = Field(
        500, description="HTTP status of those errors (429, 500, 503, …)."
    )
    SIM_SLOW_RATE: Rate = Field(0.0, description="Share of requests delayed by SIM_SLOW_MS.")
    SIM_SLOW_MS: NonNegative = Field(0.0, description="The extra delay of a slow request.")
    SIM_MALFORMED_RATE: Rate = Field(
        0.0, description="Share of turns with neither a tool call nor an answer."
    )
    SIM_SEED: int = Field(0, description="Seed of the fault-injection and jitter draws.")
    SIM_CONTROL: bool = Field(
        False,
        description="Serve `PUT /_control/faults`: the fault rates changed while it runs "
        "(the reliability campaign's bursts). Off in any deployment.",
    )
    SIM_REQUEST_LOG: Path | None = Field(
        None,
        description="Append a JSON line per answered request (its first user message, "
        "digests of the assistant turns it was sent, its answer and usage): the record a "
        "client's history is checked against.",
    )

    @model_validator(mode="after")
    def _check_script(self) -> "SimSettings":
        if self.SIM_POLICY == "script" and self.SIM_SCRIPT is None:
            raise ValueError("SIM_POLICY=script needs SIM_SCRIPT (a JSONL file)")
        return self
