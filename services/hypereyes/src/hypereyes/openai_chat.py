"""OpenAI's chat-completions wire format, as vLLM serves it: the one schema of every service
that speaks it.

The gateway answers its clients in it, policy-sim serves it and the orchestrator's policy
client sends it to vLLM. Shared here: messages and their content parts, usage, completions,
stream chunks, the model list and the error body. `VLLMChatRequest` is the request vLLM
reads, with the extensions the policy client relies on (`stop`,
`include_stop_str_in_output`, `structured_outputs`); the gateway's own request
(`hypereyes_gateway.openai.protocol`) narrows `BaseChatRequest` to what it supports.

Field names, order and defaults are the wire format: a field that is None is left out
where OpenAI and vLLM leave it out (`Omitted`), and sent as `null` where they send it.
"""

import time
import uuid
from collections.abc import Sequence
from typing import Annotated, Any, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator


def _is_none(value: Any) -> bool:
    return value is None


def omitted(description: str | None = None) -> Any:
    """An optional field that is left out of the JSON while it is None."""
    return Field(None, exclude_if=_is_none, description=description)


# Messages


class TextPart(BaseModel):
    type: Literal["text"]
    text: str


class ImageURL(BaseModel):
    url: str
    """An http(s) URL or a `data:` URL (base64)."""
    detail: str | None = None


class ImagePart(BaseModel):
    type: Literal["image_url"]
    image_url: ImageURL | None
    """None: the image sent earlier under `uuid`, taken from vLLM's multimodal cache."""
    uuid: str | None = None
    """vLLM's multimodal cache key for the image (the orchestrator sends its sha256)."""

    @model_validator(mode="after")
    def _data_or_uuid(self) -> Self:
        if self.image_url is None and self.uuid is None:
            raise ValueError("an image part without `image_url` needs the `uuid` of one sent")
        return self


ContentPart = Annotated[TextPart | ImagePart, Field(discriminator="type")]
Role = Literal["system", "developer", "user", "assistant", "tool"]


class ChatMessage(BaseModel):
    role: Role
    content: str | list[ContentPart] | None = None
    name: str | None = None

    def text(self, separator: str = "") -> str:
        """The text of the message: its text parts joined by `separator`."""
        if isinstance(self.content, str):
            return self.content
        return separator.join(p.text for p in self.content or [] if isinstance(p, TextPart))

    def image_urls(self) -> list[str]:
        if not isinstance(self.content, list):
            return []
        parts = (p for p in self.content if isinstance(p, ImagePart))
        return [p.image_url.url for p in parts if p.image_url is not None]

    def image_parts(self) -> list[ImagePart]:
        if not isinstance(self.content, list):
            return []
        return [p for p in self.content if isinstance(p, ImagePart)]


# Requests


class StreamOptions(BaseModel):
    include_usage: bool = False


class BaseChatRequest(BaseModel):
    """The parameters every speaker of the API here reads."""

    model: str
    messages: Annotated[Sequence[ChatMessage], Field(min_length=1)]
    stream: bool = False
    stream_options: StreamOptions | None = None
    max_tokens: Annotated[int, Field(ge=1)] | None = None
    max_completion_tokens: Annotated[int, Field(ge=1)] | None = None
    temperature: Annotated[float, Field(ge=0, le=2)] | None = None
    top_p: Annotated[float, Field(gt=0, le=1)] | None = None
    seed: int | None = None
    n: Annotated[int, Field(ge=1)] | None = None

    @property
    def token_limit(self) -> int | None:
        return self.max_completion_tokens or self.max_tokens


class StructuredOutputs(BaseModel):
    """vLLM's constrained decoding; the orchestrator uses its `regex` form."""

    regex: str


class VLLMChatRequest(BaseChatRequest):
    """A chat completion as vLLM reads it: OpenAI's parameters and vLLM's extensions.
    Other vLLM sampling parameters are accepted (and policy-sim ignores them)."""

    model_config = ConfigDict(extra="allow")

    stop: str | list[str] | None = None
    include_stop_str_in_output: bool = False
    """vLLM: keep the stop string that ended generation in the output."""
    structured_outputs: StructuredOutputs | None = None

    @property
    def stops(self) -> list[str]:
        if self.stop is None:
            return []
        return [self.stop] if isinstance(self.stop, str) else list(self.stop)


# Responses


class PromptTokensDetails(BaseModel):
    cached_tokens: int | None = None
    """Prompt tokens served from the prefix cache (vLLM: `--enable-prompt-tokens-details`)."""


class CompletionUsage(BaseModel):
    prompt_tokens: int
    completion_tokens: int
    total_tokens: int
    prompt_tokens_details: PromptTokensDetails | None = omitted()

    @classmethod
    def count(cls, prompt_tokens: int, completion_tokens: int) -> "CompletionUsage":
        return cls(
            prompt_tokens=prompt_tokens,
            completion_tokens=completion_tokens,
            total_tokens=prompt_tokens + completion_tokens,
        )


class AssistantMessage(BaseModel):
    role: Literal["assistant"] = "assistant"
    content: str | None
    reasoning_content: str | None = omitted(
        "The steps that led to the content (vLLM's and DeepSeek's extension)."
    )


FINISH_REASON = "`stop`, or `length` when a limit cut the content (vLLM may say more)."


class Choice(BaseModel):
    index: int = 0
    message: AssistantMessage
    finish_reason: str | None = Field(None, description=FINISH_REASON)
    logprobs: None = None
    """Never asked for here."""


def completion_id() -> str:
    return f"chatcmpl-{uuid.uuid4().hex}"


def now() -> int:
    return int(time.time())


class ChatCompletion(BaseModel):
    id: str = Field(default_factory=completion_id)
    object: Literal["chat.completion"] = "chat.completion"
    created: int = Field(default_factory=now)
    model: str
    choices: list[Choice]
    usage: CompletionUsage


class Delta(BaseModel):
    role: Literal["assistant"] | None = omitted()
    content: str | None = omitted()
    reasoning_content: str | None = omitted()


class ChunkChoice(BaseModel):
    index: int = 0
    delta: Delta
    finish_reason: str | None = Field(None, description=FINISH_REASON)
    logprobs: None = None


class ChatCompletionChunk(BaseModel):
    """One `data:` event of a streamed completion."""

    id: str
    object: Literal["chat.completion.chunk"] = "chat.completion.chunk"
    created: int
    model: str
    choices: list[ChunkChoice]
    usage: CompletionUsage | None = omitted(
        "In the last chunk, with `stream_options.include_usage`."
    )


# Models and errors


class ModelCard(BaseModel):
    id: str
    object: Literal["model"] = "model"
    created: int
    owned_by: str
    max_model_len: int | None = omitted("vLLM's: the context length.")


class ModelList(BaseModel):
    object: Literal["list"] = "list"
    data: list[ModelCard]


class OpenAIError(BaseModel):
    message: str
    type: str
    param: str | None = None
    code: int | str | None = None
    """OpenAI's: a string such as `invalid_api_key`; vLLM's: the HTTP status."""


class OpenAIErrorResponse(BaseModel):
    """The error body of OpenAI's API (and vLLM's): the SDKs raise by its status."""

    error: OpenAIError
