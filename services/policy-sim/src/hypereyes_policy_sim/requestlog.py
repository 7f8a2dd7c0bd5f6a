"""The simulator's own record of what it answered (`SIM_REQUEST_LOG`), one JSON line per
request: whoever checks a run's history (the reliability campaign) compares the turns a
run kept against the turns the policy was asked for and gave."""

import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import IO

from pydantic import BaseModel

from hypereyes.openai_chat import ChatMessage, CompletionUsage


def digest(text: str) -> str:
    """A turn's text, shortened: what the log keeps of the turns a request was sent."""
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class Answered(BaseModel):
    user: str
    """The first user message's text: the question, and whatever tags its client put in."""
    history: list[str]
    """`digest` of each assistant message the request was sent, in order."""
    answer: str
    prompt_tokens: int
    completion_tokens: int

    @classmethod
    def of(cls, messages: Sequence[ChatMessage], answer: str, usage: CompletionUsage) -> "Answered":
        user = next((m.text() for m in messages if m.role == "user"), "")
        history = [digest(m.text()) for m in messages if m.role == "assistant"]
        return cls(
            user=user,
            history=history,
            answer=answer,
            prompt_tokens=usage.prompt_tokens,
            completion_tokens=usage.completion_tokens,
        )


class RequestLog:
    def __init__(self, path: Path) -> None:
        self._file: IO[str] = path.open("a", encoding="utf-8")

    def write(self, answered: Answered) -> None:
        # One write and a flush per line: a killed simulator leaves whole lines behind.
        self._file.write(answered.model_dump_json() + "\n")
        self._file.flush()


def read(path: Path) -> list[Answered]:
    lines = path.read_text(encoding="utf-8").splitlines()
    return [Answered.model_validate_json(line) for line in lines if line]
