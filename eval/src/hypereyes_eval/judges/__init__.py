"""Judges: whether a response answers an item. `match` is offline and deterministic;
`llm` asks an OpenAI-compatible model with the paper's judge prompt."""

from typing import Protocol

from hypereyes_eval.bench import Answer
from hypereyes_eval.records import Judgement


class JudgeUnavailable(Exception):
    """The judge can't be asked (an LLM judge's model unreachable, say): not a verdict, so
    nothing judged before is replaced."""


class Judge(Protocol):
    name: str

    async def judge(self, question: str, response: str, answers: list[Answer]) -> Judgement: ...

    async def aclose(self) -> None: ...


def gold_text(answers: list[Answer]) -> str:
    """The gold answers as one line: the first, then what else is accepted."""
    texts = [answer if isinstance(answer, str) else ", ".join(answer) for answer in answers]
    first, others = texts[0], texts[1:]
    return f"{first} (also accepted: {'; '.join(others)})" if others else first
