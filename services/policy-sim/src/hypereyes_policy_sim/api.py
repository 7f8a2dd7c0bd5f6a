"""policy-sim's API: vLLM's OpenAI chat schema (`hypereyes.openai_chat`), and vLLM's error
body, which also says `"object": "error"`."""

from typing import Any, Literal

from hypereyes.openai_chat import OpenAIError, OpenAIErrorResponse


class ErrorResponse(OpenAIErrorResponse):
    object: Literal["error"] = "error"

    @classmethod
    def of(cls, status: int, message: str, type: str, param: str | None = None) -> dict[str, Any]:
        return cls(
            error=OpenAIError(message=message, type=type, param=param, code=status)
        ).model_dump()
