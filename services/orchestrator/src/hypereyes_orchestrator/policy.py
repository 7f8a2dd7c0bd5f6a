"""The policy client: OpenAI-compatible chat completions against vLLM (or policy-sim).

Generation stops at `</tool_call>` and `</answer>`, kept in the output
(`include_stop_str_in_output`, a vLLM extension), so each turn is one action. Retries
back off (full jitter) on 429, 5xx, timeouts and connection errors only.
"""

import asyncio
from dataclasses import dataclass
from typing import Any

import aiohttp
from opentelemetry import trace
from pydantic import TypeAdapter, ValidationError
from tenacity import AsyncRetrying, retry_if_exception, stop_after_attempt, wait_random_exponential

from hypereyes.http_session import HttpSession
from hypereyes.openai_chat import (
    ChatCompletion,
    ChatMessage,
    OpenAIErrorResponse,
    StructuredOutputs,
    VLLMChatRequest,
)
from hypereyes.protocol.actions import clean_text
from hypereyes.protocol.constraints import actions, answer_only
from hypereyes_orchestrator.api import RunOptions
from hypereyes_orchestrator.settings import OrchestratorSettings

STOPS = ["</tool_call>", "</answer>"]
_MESSAGES = TypeAdapter(list[ChatMessage])
_tracer = trace.get_tracer(__name__)


class PolicyError(Exception):
    """The policy refused the request (a 4xx): retrying would not help."""


class PolicyUnavailable(Exception):
    """The policy could not be reached or kept failing, retries included."""


class _Retryable(Exception):
    pass


@dataclass(frozen=True)
class Completion:
    text: str
    prompt_tokens: int
    completion_tokens: int
    finish_reason: str
    cached_tokens: int | None = None
    """Prompt tokens served from vLLM's prefix cache (`--enable-prompt-tokens-details`)."""


class PolicyClient:
    def __init__(self, settings: OrchestratorSettings):
        self._settings = settings
        self._url = f"{settings.POLICY_URL.rstrip('/')}/chat/completions"
        # A turn past the connection limit waits for one, unbounded here: the run's own
        # timeout bounds it. Connecting and each read are bounded.
        timeout_s = settings.POLICY_TIMEOUT_S
        self._http = HttpSession(
            limit=settings.POLICY_MAX_CONNECTIONS,
            timeout=aiohttp.ClientTimeout(sock_connect=timeout_s, sock_read=timeout_s),
        )

    @property
    def model(self) -> str:
        return self._settings.POLICY_MODEL

    async def complete(
        self, messages: list[dict[str, Any]], options: RunOptions, *, last: bool = False
    ) -> Completion:
        """One turn. `last`: no tool call is allowed any more (the answer is due)."""
        request = VLLMChatRequest(
            model=self.model,
            messages=_MESSAGES.validate_python(messages),
            temperature=options.temperature,
            top_p=options.top_p,
            max_tokens=options.max_tokens_per_turn,
            stop=STOPS,
            include_stop_str_in_output=True,
            seed=options.seed,
            structured_outputs=self._grammar(last),
        )
        retrying = AsyncRetrying(
            stop=stop_after_attempt(self._settings.POLICY_MAX_RETRIES + 1),
            wait=wait_random_exponential(multiplier=self._settings.POLICY_BACKOFF_S, max=10),
            retry=retry_if_exception(lambda e: isinstance(e, _Retryable)),
            reraise=True,
        )
        with _tracer.start_as_current_span(
            f"chat {self.model}",
            kind=trace.SpanKind.CLIENT,
            attributes={"gen_ai.operation.name": "chat", "gen_ai.request.model": self.model},
        ) as span:
            try:
                async for attempt in retrying:
                    with attempt:
                        completion = await self._post(request)
            except _Retryable as exc:
                raise PolicyUnavailable(str(exc)) from None
            span.set_attribute("gen_ai.usage.input_tokens", completion.prompt_tokens)
            span.set_attribute("gen_ai.usage.output_tokens", completion.completion_tokens)
            return completion

    def _grammar(self, last: bool) -> StructuredOutputs | None:
        """The action grammar (answer-only when the answer is due) under constrained decoding."""
        if self._settings.POLICY_CONSTRAINED_DECODING != "actions":
            return None
        grammar = answer_only if last else actions
        return StructuredOutputs(regex=grammar(self._settings.POLICY_CONSTRAINED_MAX_CHARS))

    async def _post(self, request: VLLMChatRequest) -> Completion:
        try:
            # Off the event loop: the body carries every attached image as base64. What was
            # not set (or is None) is not sent: vLLM's defaults apply.
            content = await asyncio.to_thread(
                request.model_dump_json, exclude_unset=True, exclude_none=True
            )
            headers = {"content-type": "application/json"}
            async with self._http().post(self._url, data=content, headers=headers) as response:
                status, body = response.status, await response.read()
        except TimeoutError:
            raise _Retryable(
                f"the policy timed out after {self._settings.POLICY_TIMEOUT_S:g} s"
            ) from None
        except aiohttp.ClientError as exc:
            raise _Retryable(f"the policy is unreachable ({type(exc).__name__})") from None
        if status == 429 or status >= 500:
            raise _Retryable(f"the policy answered {status}")
        if status != 200:
            raise PolicyError(f"the policy refused the turn ({status}): {_error(body)}")
        try:
            answer = ChatCompletion.model_validate_json(body)
            choice = answer.choices[0]
        except (ValidationError, IndexError):
            raise PolicyError("the policy's answer is not a chat completion") from None
        details = answer.usage.prompt_tokens_details
        return Completion(
            text=clean_text(choice.message.content or ""),
            prompt_tokens=answer.usage.prompt_tokens,
            completion_tokens=answer.usage.completion_tokens,
            finish_reason=str(choice.finish_reason),
            cached_tokens=details.cached_tokens if details else None,
        )

    async def aclose(self) -> None:
        await self._http.aclose()


def _error(body: bytes) -> str:
    """The message of an OpenAI-shaped error body, else the start of the body."""
    try:
        return OpenAIErrorResponse.model_validate_json(body).error.message
    except ValidationError:
        return body[:200].decode(errors="replace")
