"""What every OpenAI surface does alike: the model asked for is the one served, its
sampling parameters become the run's options, the parameters it ignored are named in a
header (and the debug log), and a stream cut off says how to read the run on."""

import logging

from hypereyes_api.runs import RunOptions, RunResult
from hypereyes_gateway import steps
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.gateway import Gateway
from hypereyes_gateway.openai.chat.protocol import ChatRun
from hypereyes_orchestrator.client import TooSlow

log = logging.getLogger(__name__)
IGNORED_HEADER = "X-HyperEyes-Ignored-Params"


def check_model(asked: str, served: str) -> None:
    if asked != served:
        raise ApiError(404, f"the model `{asked}` does not exist; this server has `{served}`")


def run_options(temperature: float | None, top_p: float | None, seed: int | None) -> RunOptions:
    return RunOptions(
        temperature=temperature if temperature is not None else 0.0,
        top_p=top_p if top_p is not None else 1.0,
        seed=seed,
    )


def ignored_header(ignored: list[str], surface: str) -> dict[str, str]:
    """The header naming what a request set that changes nothing here, as vLLM logs it."""
    if not ignored:
        return {}
    log.debug("%s: ignored parameters %s", surface, ", ".join(ignored))
    return {IGNORED_HEADER: ", ".join(ignored)}


def run_summary(run_id: str, result: RunResult) -> ChatRun:
    """The `hypereyes` extension field: the run behind the answer."""
    return ChatRun(
        run_id=run_id,
        status=result.status,
        tool_rounds=result.tool_rounds,
        tool_invocations=result.tool_invocations,
    )


def cut_off(run_id: str, exc: Exception) -> str:
    if isinstance(exc, ApiError):  # the run is gone
        return exc.message
    why = "read too slowly" if isinstance(exc, TooSlow) else "lost the service's store"
    return f"the stream {why}; the run goes on: read it at /v1/runs/{run_id}"


async def step_texts(gateway: Gateway, key_id: str, run_id: str) -> list[str]:
    """Follow the run to its end: its search steps, as a person reads them."""
    found: list[str] = []
    async for event in gateway.follow(key_id, run_id):
        text = steps.describe(event)
        if text:
            found.append(text)
    return found
