"""One simulated chat completion: checked like vLLM checks it, then planned, then played.

Planning decides everything up front — the policy's turn, stop strings and token limit,
usage, injected faults, latency — so the non-streaming and streaming answers are the same
completion, only delivered differently.
"""

import asyncio
import contextlib
import random
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from typing import Literal

from hypereyes.images import ImageError
from hypereyes.openai_chat import (
    AssistantMessage,
    ChatCompletion,
    ChatCompletionChunk,
    Choice,
    ChunkChoice,
    CompletionUsage,
    Delta,
    VLLMChatRequest,
    completion_id,
)
from hypereyes_policy_sim import metrics
from hypereyes_policy_sim.api import Faults
from hypereyes_policy_sim.latency import timing
from hypereyes_policy_sim.media import CacheMiss, MediaCache
from hypereyes_policy_sim.policies import Policy, PolicyError
from hypereyes_policy_sim.policies.heuristic import HeuristicPolicy
from hypereyes_policy_sim.policies.script import ScriptPolicy
from hypereyes_policy_sim.requestlog import Answered, RequestLog
from hypereyes_policy_sim.settings import SimSettings
from hypereyes_policy_sim.tokens import CHARS_PER_TOKEN, prompt_tokens, text_tokens

MALFORMED_TURN = "<reason>I am not sure which tool to use.</reason>"
FinishReason = Literal["stop", "length"]


class SimError(Exception):
    """Answered as an OpenAI-shaped error with this status."""

    def __init__(self, status: int, message: str, type: str = "BadRequestError") -> None:
        super().__init__(message)
        self.status, self.message, self.type = status, message, type


@dataclass(frozen=True)
class Plan:
    text: str
    finish: FinishReason
    usage: CompletionUsage
    wait_s: float
    """Before the first token (time to first token, plus an injected slowdown)."""
    itl_s: float
    reasoning_s: float = 0.0
    """The hidden reasoning's tokens, after the first token and before the text."""
    answered: Answered | None = None
    """What the request log keeps of it, written once it has been answered."""


def cut(text: str, request: VLLMChatRequest) -> tuple[str, FinishReason]:
    """Apply `stop` (keeping the stop string with include_stop_str_in_output, as vLLM
    does) and the token limit."""
    ends = [(at + len(stop), at) for stop in request.stops if stop and (at := text.find(stop)) >= 0]
    if ends:  # the stop that completes first, as vLLM stops at it while generating
        end, start = min(ends)
        text = text[:end] if request.include_stop_str_in_output else text[:start]
    limit = request.token_limit
    if limit is not None and text_tokens(text) > limit:
        return text[: limit * CHARS_PER_TOKEN], "length"
    return text, "stop"


def make_policy(settings: SimSettings) -> Policy:
    if settings.SIM_SCRIPT is None:
        return HeuristicPolicy()
    otherwise = HeuristicPolicy() if settings.SIM_POLICY == "heuristic" else None
    return ScriptPolicy(settings.SIM_SCRIPT, otherwise)


class Simulator:
    def __init__(self, settings: SimSettings) -> None:
        self._settings = settings
        self._policy = make_policy(settings)
        self._rng = random.Random(settings.SIM_SEED)
        self.faults = Faults(
            error_rate=settings.SIM_ERROR_RATE,
            error_status=settings.SIM_ERROR_STATUS,
            slow_rate=settings.SIM_SLOW_RATE,
            slow_ms=settings.SIM_SLOW_MS,
            malformed_rate=settings.SIM_MALFORMED_RATE,
        )
        self._log = RequestLog(settings.SIM_REQUEST_LOG) if settings.SIM_REQUEST_LOG else None
        self.model = settings.SIM_SERVED_MODEL
        self._running = 0
        self._media = MediaCache(int(settings.SIM_MM_CACHE_MB * 1e6), self.model)
        metrics.WAITING.labels(self.model).set(0)

    def _draw(self, rate: float, fault: str) -> bool:
        hit = self._rng.random() < rate
        if hit:
            metrics.INJECTED_FAULTS.labels(fault).inc()
        return hit

    async def plan(self, request: VLLMChatRequest) -> Plan:
        settings = self._settings
        if request.model != self.model:
            raise SimError(404, f"The model `{request.model}` does not exist.", "NotFoundError")
        if (request.n or 1) > 1:
            raise SimError(400, "n: the simulator makes one choice per request (n = 1)")
        try:
            self._media.resolve(request.messages)
        except CacheMiss as exc:
            raise SimError(400, str(exc)) from None
        try:
            prompt = prompt_tokens(request.messages)
        except ImageError as exc:
            raise SimError(400, str(exc)) from None
        wanted = request.token_limit or 0
        if prompt + wanted > settings.SIM_MAX_MODEL_LEN:
            raise SimError(
                400,
                f"This model's maximum context length is {settings.SIM_MAX_MODEL_LEN} tokens. "
                f"However, you requested {prompt + wanted} tokens ({prompt} in the messages, "
                f"{wanted} in the completion).",
            )
        faults = self.faults
        if self._draw(faults.error_rate, "error"):
            kind = "RateLimitError" if faults.error_status == 429 else "InternalServerError"
            raise SimError(faults.error_status, "injected fault", kind)
        try:  # a thread: the heuristic decodes images
            turn = await asyncio.to_thread(self._policy.next_turn, request)
        except (PolicyError, ImageError) as exc:
            raise SimError(400, str(exc)) from None
        if self._draw(faults.malformed_rate, "malformed"):
            turn = MALFORMED_TURN
        text, finish = cut(turn, request)
        reasoning = settings.SIM_REASONING_TOKENS
        delay = timing(settings, prompt, self._running + 1, self._rng)
        slow_s = faults.slow_ms / 1000 if self._draw(faults.slow_rate, "slow") else 0
        usage = CompletionUsage.count(prompt, text_tokens(text) + reasoning)
        return Plan(
            text,
            finish,
            usage,
            wait_s=delay.ttft_s + slow_s,
            itl_s=delay.itl_s,
            reasoning_s=delay.itl_s * reasoning,
            answered=Answered.of(request.messages, text, usage) if self._log else None,
        )

    def _answered(self, plan: Plan) -> None:
        if self._log and plan.answered:
            self._log.write(plan.answered)

    @contextlib.contextmanager
    def _running_request(self, plan: Plan) -> Iterator[None]:
        self._running += 1
        metrics.RUNNING.labels(self.model).set(self._running)
        started = time.monotonic()
        try:
            yield
        finally:
            self._running -= 1
            metrics.RUNNING.labels(self.model).set(self._running)
            metrics.PROMPT_TOKENS.labels(self.model).inc(plan.usage.prompt_tokens)
            metrics.GENERATION_TOKENS.labels(self.model).inc(plan.usage.completion_tokens)
            metrics.SUCCESS.labels(self.model, plan.finish).inc()
            metrics.E2E.labels(self.model).observe(time.monotonic() - started)

    async def complete(self, plan: Plan) -> ChatCompletion:
        with self._running_request(plan):
            await asyncio.sleep(plan.wait_s)
            metrics.TTFT.labels(self.model).observe(plan.wait_s)
            await asyncio.sleep(plan.itl_s * max(0, plan.usage.completion_tokens - 1))
        self._answered(plan)
        message = AssistantMessage(content=plan.text)
        return ChatCompletion(
            model=self.model,
            choices=[Choice(message=message, finish_reason=plan.finish)],
            usage=plan.usage,
        )

    async def stream(self, plan: Plan, *, include_usage: bool) -> AsyncIterator[str]:
        """Server-sent events as vLLM sends them: a role chunk, content chunks of about a
        token each, a finish chunk, a usage chunk when asked for, then [DONE]."""
        chunk_id, created = completion_id(), int(time.time())

        def event(delta: Delta, reason: FinishReason | None = None) -> str:
            choice = ChunkChoice(delta=delta, finish_reason=reason)
            chunk = ChatCompletionChunk(
                id=chunk_id, created=created, model=self.model, choices=[choice]
            )
            return f"data: {chunk.model_dump_json(exclude_none=True)}\n\n"

        with self._running_request(plan):
            await asyncio.sleep(plan.wait_s)
            metrics.TTFT.labels(self.model).observe(plan.wait_s)
            yield event(Delta(role="assistant", content=""))
            await asyncio.sleep(plan.reasoning_s)
            text = plan.text
            for start in range(0, len(text), CHARS_PER_TOKEN):
                if start and plan.itl_s:
                    await asyncio.sleep(plan.itl_s)
                    metrics.ITL.labels(self.model).observe(plan.itl_s)
                yield event(Delta(content=text[start : start + CHARS_PER_TOKEN]))
            yield event(Delta(), plan.finish)
            if include_usage:
                usage = ChatCompletionChunk(
                    id=chunk_id, created=created, model=self.model, choices=[], usage=plan.usage
                )
                yield f"data: {usage.model_dump_json(exclude_none=True)}\n\n"
            yield "data: [DONE]\n\n"
        self._answered(plan)
