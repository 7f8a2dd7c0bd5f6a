"""policy-sim's API: vLLM's OpenAI chat schema (`hypereyes.openai_chat`), and vLLM's error
body, which also says `"object": "error"`."""

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from hypereyes.openai_chat import OpenAIError, OpenAIErrorResponse


class ErrorResponse(OpenAIErrorResponse):
    object: Literal["error"] = "error"

    @classmethod
    def of(cls, status: int, message: str, type: str, param: str | None = None) -> dict[str, Any]:
        return cls(
            error=OpenAIError(message=message, type=type, param=param, code=status)
        ).model_dump()


class Faults(BaseModel):
    """The injected faults: from the settings at start, changed by `PUT /_control/faults`
    when `SIM_CONTROL` is on."""

    model_config = ConfigDict(extra="forbid")

    error_rate: Annotated[float, Field(ge=0, le=1)] = 0.0
    error_status: Annotated[int, Field(ge=400, le=599)] = 500
    slow_rate: Annotated[float, Field(ge=0, le=1)] = 0.0
    slow_ms: Annotated[float, Field(ge=0)] = 0.0
    malformed_rate: Annotated[float, Field(ge=0, le=1)] = 0.0
