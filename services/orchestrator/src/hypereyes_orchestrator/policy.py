"""The policy client: OpenAI-compatible chat completions against vLLM (or policy-sim).

Generation stops at `</tool_call>` and `</answer>`, kept in the output
(`include_stop_str_in_output`, a vLLM extension), so each turn is one action. Retries
back off (full jitter) on 429, 5xx, timeouts and connection errors only.
"""

import asyncio
import logging
import time
from dataclasses import dataclass
from typing import Any

import aiohttp
from opentelemetry import trace
from pydantic import ValidationError
from pydantic_core import to_json
from tenacity import AsyncRetrying, retry_if_exception, stop_after_delay, wait_random_exponential

from hypereyes.http_session import HttpSession
from hypereyes.openai_chat import ChatCompletion, OpenAIErrorResponse, StructuredOutputs
from hypereyes.protocol.actions import clean_text
from hypereyes.protocol.constraints import actions, answer_only
from hypereyes.service_token import bearer
from hypereyes_api.runs import RunOptions
from hypereyes_orchestrator import metrics
from hypereyes_orchestrator.settings import OrchestratorSettings
from hypereyes_orchestrator.transcript import Body, Transcript

STOPS = ["</tool_call>", "</answer>"]
RESEND_WARNING_EVERY_S = 60.0
log = logging.getLogger(__name__)
_tracer = trace.get_tracer(__name__)


class PolicyError(Exception):
    """The policy refused the request (a 4xx): retrying would not help."""

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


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
        self._warned_at = -RESEND_WARNING_EVERY_S
        self._http = HttpSession(
            limit=settings.POLICY_MAX_CONNECTIONS,
            timeout=aiohttp.ClientTimeout(sock_connect=timeout_s, sock_read=timeout_s),
            headers=bearer(settings.service_token),
        )

    @property
    def model(self) -> str:
        return self._settings.POLICY_MODEL

    def transcript(self, messages: list[dict[str, Any]]) -> Transcript:
        """A run's conversation as this client sends it (`messages` only grows)."""
        return Transcript(messages, by_uuid=self._settings.POLICY_MEDIA_BY_UUID)

    async def complete(
        self, transcript: Transcript, options: RunOptions, *, last: bool = False
    ) -> Completion:
        """One turn. `last`: no tool call is allowed any more (the answer is due)."""
        params = self._params(options, last)
        with _tracer.start_as_current_span(
            f"chat {self.model}",
            kind=trace.SpanKind.CLIENT,
            attributes={"gen_ai.operation.name": "chat", "gen_ai.request.model": self.model},
        ) as span:
            body = await _body(transcript)
            try:
                completion = await self._send(params, body)
            except PolicyError as exc:
                if exc.status != 400 or not body.uuid_images:
                    raise
                # The policy no longer holds an image named by uuid alone: vLLM answers
                # "Cache miss for image at index …" (with its processor cache off, a
                # processor error). Once more with every image's bytes.
                metrics.MEDIA_RESENDS.inc()
                span.add_event("hypereyes.media_resent", {"hypereyes.refusal": str(exc)[:200]})
                self._warn_resend()
                transcript.forget()
                body = await _body(transcript)
                completion = await self._send(params, body)
            transcript.taken(body)
            span.set_attribute("hypereyes.images.data", body.data_images)
            span.set_attribute("hypereyes.images.uuid", body.uuid_images)
            span.set_attribute("gen_ai.usage.input_tokens", completion.prompt_tokens)
            span.set_attribute("gen_ai.usage.output_tokens", completion.completion_tokens)
            return completion

    def _params(self, options: RunOptions, last: bool) -> bytes:
        """The request's members besides `messages`, as JSON without its braces. What is
        None is not sent: vLLM's defaults apply."""
        grammar = self._grammar(last)
        params = {
            "model": self.model,
            "temperature": options.temperature,
            "top_p": options.top_p,
            "max_tokens": options.max_tokens_per_turn,
            "stop": STOPS,
            "include_stop_str_in_output": True,
            "seed": options.seed,
            "structured_outputs": grammar.model_dump() if grammar else None,
        }
        return to_json({k: v for k, v in params.items() if v is not None})[1:-1]

    async def _send(self, params: bytes, body: Body) -> Completion:
        """The request, retried on what may pass (429, 5xx, timeouts, connection errors)."""
        content = b"".join((b'{"messages":', *body.pieces(), b",", params, b"}"))
        metrics.POLICY_REQUEST_BYTES.observe(len(content))
        started = time.monotonic()
        retrying = AsyncRetrying(
            stop=stop_after_delay(self._settings.POLICY_RETRY_S),
            wait=wait_random_exponential(multiplier=self._settings.POLICY_BACKOFF_S, max=10),
            retry=retry_if_exception(lambda e: isinstance(e, _Retryable)),
            reraise=True,
        )
        try:
            async for attempt in retrying:
                with attempt:
                    completion = await self._post(content)
        except _Retryable as exc:
            raise PolicyUnavailable(self._gave_up(exc, started)) from None
        metrics.POLICY_IMAGES.labels("data").inc(body.data_images)
        metrics.POLICY_IMAGES.labels("uuid").inc(body.uuid_images)
        return completion

    def _gave_up(self, exc: _Retryable, started: float) -> str:
        if not self._settings.POLICY_RETRY_S:
            return str(exc)
        return f"{exc}; tried again for {time.monotonic() - started:.0f} s (POLICY_RETRY_S)"

    def _grammar(self, last: bool) -> StructuredOutputs | None:
        """The action grammar (answer-only when the answer is due) under constrained decoding."""
        if self._settings.POLICY_CONSTRAINED_DECODING != "actions":
            return None
        grammar = answer_only if last else actions
        return StructuredOutputs(regex=grammar(self._settings.POLICY_CONSTRAINED_MAX_CHARS))

    async def _post(self, content: bytes) -> Completion:
        try:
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
            message = f"the policy refused the turn ({status}): {_error(body)}"
            raise PolicyError(message, status)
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

    def _warn_resend(self) -> None:
        now = time.monotonic()
        if now - self._warned_at < RESEND_WARNING_EVERY_S:
            return
        self._warned_at = now
        log.warning(
            "the policy refused a turn that named its images by uuid: sent again with their "
            "bytes (hypereyes_policy_media_resends_total). Now and then: vLLM evicted them or "
            "restarted. On every turn: vLLM's multimodal processor cache is off, or replicas "
            "behind a balancer without session affinity; set POLICY_MEDIA_BY_UUID=false"
        )

    async def aclose(self) -> None:
        await self._http.aclose()


def _error(body: bytes) -> str:
    """The message of an OpenAI-shaped error body, else the start of the body."""
    try:
        return OpenAIErrorResponse.model_validate_json(body).error.message
    except ValidationError:
        return body[:200].decode(errors="replace")


async def _body(transcript: Transcript) -> Body:
    # Off the event loop when it encodes images (their base64 runs to megabytes).
    if transcript.needs_encoding():
        return await asyncio.to_thread(transcript.body)
    return transcript.body()
