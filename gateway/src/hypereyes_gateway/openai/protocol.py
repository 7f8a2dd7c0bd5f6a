"""The gateway's OpenAI-compatible chat API: the request it accepts, and the completion and
chunks it answers with, on the shared schema (`hypereyes.openai_chat`).

The request forbids what the agent does not support: an unknown field is a 400 naming
it, and parameters of OpenAI's API that would change nothing here (tools, stop sequences,
several choices, …) are refused by name rather than ignored.
"""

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
from hypereyes_orchestrator.api import RunStatus

UNSUPPORTED = {
    "tools": "tool definitions (the agent's tools are its own)",
    "tool_choice": "tool choice",
    "functions": "functions",
    "function_call": "function calls",
    "parallel_tool_calls": "tool calls",
    "audio": "audio output",
    "response_format": "response formats",
    "logit_bias": "logit bias",
    "prediction": "predicted outputs",
    "stop": "stop sequences (the agent's turns have their own)",
}
"""OpenAI's parameters the gateway refuses by name, and what they would have asked for."""


def _refused(param: str, message: str) -> PydanticCustomError:
    # The context's `param` names the parameter in the error (`errors.validation_message`).
    return PydanticCustomError("unsupported", message, {"param": param})


class RequestMessage(ChatMessage):
    """Tool messages are refused: the agent runs its own tools; so are images by `uuid`
    alone: the gateway keeps no image from one request to the next."""

    role: Literal["system", "developer", "user", "assistant"]

    @model_validator(mode="after")
    def _images_with_data(self) -> Self:
        if any(part.image_url is None for part in self.image_parts()):
            raise _refused(
                "messages",
                "an image part needs its `image_url`: images sent by `uuid` alone are not "
                "supported (the gateway keeps no image between requests)",
            )
        return self


class ChatRequest(BaseChatRequest):
    model_config = ConfigDict(extra="forbid")

    messages: Annotated[list[RequestMessage], Field(min_length=1)]
    logprobs: bool | None = None
    top_logprobs: int | None = None
    modalities: list[str] | None = None
    user: str | None = None
    metadata: dict[str, str] | None = None
    presence_penalty: float | None = None
    frequency_penalty: float | None = None
    store: bool | None = None

    @model_validator(mode="before")
    @classmethod
    def _refuse_unsupported(cls, data: Any) -> Any:
        # Before the fields, so that `tools` is named even where the rest is wrong too.
        if isinstance(data, dict):
            for name, what in UNSUPPORTED.items():
                if data.get(name) is not None:
                    raise _refused(name, f"`{name}` is not supported: {what}")
        return data

    @model_validator(mode="after")
    def _one_text_answer(self) -> Self:
        if (self.n or 1) > 1:
            raise _refused("n", "`n` > 1 is not supported: one answer per run")
        if self.logprobs or self.top_logprobs:
            raise _refused("logprobs", "`logprobs` is not supported")
        if self.modalities and set(self.modalities) != {"text"}:
            raise _refused("modalities", "only the text modality is supported")
        return self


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
