"""The gateway's OpenAI-compatible chat API: the request it accepts, and the completion and
chunks it answers with, on the shared schema (`hypereyes.openai_chat`).

The request is read as vLLM reads one: a parameter the agent can't honour (tools, stop
sequences, several choices, a response format, …) is a 400 that names it; any other
parameter it does not use — OpenAI's (`presence_penalty`, `store`, `service_tier`,
`reasoning_effort`, …), vLLM's (`ignore_eos`, `top_k`, …) or one outside both — is
accepted, ignored and listed (`ChatRequest.ignored`), never refused.
"""

import re
from collections.abc import Callable
from typing import Annotated, Any, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic_core import PydanticCustomError

from hypereyes.openai_chat import (
    BaseChatRequest,
    ChatCompletion,
    ChatCompletionChunk,
    ChatMessage,
    omitted,
)
from hypereyes_api.runs import RunStatus


def off(value: Any) -> bool:
    """A value that asks for nothing: absent, null, false, empty."""
    return value is None or value is False or value in ("", [], {})


# Each parameter whose meaning the agent can't honour: when its value asks for something,
# and what that would be. Any other value of it changes nothing here.
Rules = dict[str, tuple[Callable[[Any], bool], str]]
"""Parameters that can't be honoured: when a value asks for something, and what."""
REFUSED: Rules = {
    "tools": (off, "tool definitions (the agent's tools are its own)"),
    "functions": (off, "functions (the agent's tools are its own)"),
    "tool_choice": (lambda v: off(v) or v in ("none", "auto"), "a tool choice"),
    "function_call": (lambda v: off(v) or v in ("none", "auto"), "function calls"),
    "audio": (off, "audio output"),
    "response_format": (
        lambda v: off(v) or v == {"type": "text"},
        "response formats other than text (the agent answers in its own words)",
    ),
    "logit_bias": (off, "logit bias"),
    "prediction": (off, "predicted outputs"),
    "stop": (off, "stop sequences (the agent's turns have their own)"),
    "structured_outputs": (off, "structured outputs"),
    "guided_json": (off, "guided decoding"),
    "guided_regex": (off, "guided decoding"),
    "guided_choice": (off, "guided decoding"),
    "guided_grammar": (off, "guided decoding"),
    "echo": (off, "echoing the prompt"),
    "use_beam_search": (off, "beam search"),
    "best_of": (lambda v: off(v) or v == 1, "several candidates (one answer per run)"),
}
"""OpenAI's and vLLM's parameters that the gateway refuses when set, and what they would
have asked for. Every other parameter the agent does not use is accepted and ignored, as
vLLM does: listed in `X-HyperEyes-Ignored-Params` and the debug log."""
MAX_LISTED = 32
MAX_MESSAGES = 512
"""Messages of a chat, items of a response's input: far more than a conversation within
`GATEWAY_MAX_CONTEXT_CHARS` has, and refused before the rest is validated."""
NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def refused(param: str, message: str) -> PydanticCustomError:
    # The context's `param` names the parameter in the error (`errors.validation_message`).
    return PydanticCustomError("unsupported", message, {"param": param})


def refuse_unsupported(data: Any, rules: Rules) -> None:
    """Raise for the first parameter of `data` that `rules` says can't be honoured."""
    if isinstance(data, dict):
        for name, (harmless, what) in rules.items():
            if not harmless(data.get(name)):
                raise refused(name, f"`{name}` is not supported: {what}")


def ignored(request: BaseModel) -> list[str]:
    """The parameters a request set that change nothing here (its extra fields, not null),
    by name: at most `MAX_LISTED`, and `?` for a name no header could carry."""
    names = sorted(k for k, v in (request.model_extra or {}).items() if v is not None)
    return [name if NAME.match(name) else "?" for name in names[:MAX_LISTED]]


class RequestMessage(ChatMessage):
    """Tool messages are refused: the agent runs its own tools; so are images by `uuid`
    alone: the gateway keeps no image from one request to the next."""

    role: Literal["system", "developer", "user", "assistant"]

    @model_validator(mode="after")
    def _images_with_data(self) -> Self:
        if any(part.image_url is None for part in self.image_parts()):
            raise refused(
                "messages",
                "an image part needs its `image_url`: images sent by `uuid` alone are not "
                "supported (the gateway keeps no image between requests)",
            )
        return self


class ChatRequest(BaseChatRequest):
    """What the agent uses of a chat request; anything else is kept in `model_extra`,
    unused (`ignored`), unless `REFUSED` says it can't be honoured."""

    model_config = ConfigDict(extra="allow")

    messages: Annotated[list[RequestMessage], Field(min_length=1, max_length=MAX_MESSAGES)]
    logprobs: bool | None = None
    top_logprobs: int | None = None
    modalities: list[str] | None = None

    @model_validator(mode="before")
    @classmethod
    def _refuse_unsupported(cls, data: Any) -> Any:
        # Before the fields, so that `tools` is named even where the rest is wrong too.
        refuse_unsupported(data, REFUSED)
        return data

    @model_validator(mode="after")
    def _one_text_answer(self) -> Self:
        if (self.n or 1) > 1:
            raise refused("n", "`n` > 1 is not supported: one answer per run")
        if self.logprobs or self.top_logprobs:
            raise refused("logprobs", "`logprobs` is not supported")
        if self.modalities and set(self.modalities) != {"text"}:
            raise refused("modalities", "only the text modality is supported")
        return self

    @property
    def ignored(self) -> list[str]:
        return ignored(self)


class ChatRun(BaseModel):
    """The gateway's extension of a completion (`hypereyes`): the run behind it."""

    run_id: str
    status: RunStatus
    tool_rounds: int
    tool_invocations: int


class Completion(ChatCompletion):
    hypereyes: ChatRun


class Chunk(ChatCompletionChunk):
    hypereyes: ChatRun | None = omitted("With the usage, in the last chunk.")
