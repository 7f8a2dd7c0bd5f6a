"""The paper's prompt templates (appendix "Prompt Templates"), verbatim from its text.

The files in `prompts/` are copied byte for byte out of the paper's source, so a reader
can diff them against it; `tests/unit/test_protocol.py` does.
"""

from collections.abc import Sequence
from functools import cache
from importlib import resources
from typing import Literal

SystemPrompt = Literal["ugs", "trajectory"]

_FILES: dict[SystemPrompt, str] = {
    "ugs": "ugs_system.txt",  # "HyperEyes System Prompt (Unified Grounded Search)"
    "trajectory": "trajectory_system.txt",  # "System Prompt for Trajectory Construction"
}


@cache
def _read(name: str) -> str:
    return (resources.files(__package__) / "prompts" / name).read_text(encoding="utf-8")


def system_prompt(variant: SystemPrompt = "ugs") -> str:
    """`ugs` for serving; `trajectory`, the stricter one, for generating SFT data."""
    return _read(_FILES[variant])


def judge_prompt(question: str, response: str, correct_answer: str) -> str:
    """The paper's "LLM Judge Prompt", filled in."""
    return _read("judge.txt").format(
        question=question, response=response, correct_answer=correct_answer
    )


def with_images(text: str, first: int, count: int) -> str:
    """A message's text naming the images it came with (`img_{first}`…), for a question
    asked over several messages: which picture "this one" is stays with its words. (The
    input images are `img_0`… in the order they came, as the system prompt names them.)"""
    if count == 0:
        return text
    ids = ", ".join(f"img_{n}" for n in range(first, first + count))
    return f"{text} ({'image' if count == 1 else 'images'} {ids})"


def follow_up(question: str, history: Sequence[tuple[str, str]]) -> str:
    """The question text of a follow-up: earlier questions and answers first, as context.

    The checkpoint was trained on one question per conversation, so earlier exchanges are
    given in the question itself, plainly labelled; without history it is the question.
    """
    if not history:
        return question
    earlier = "\n".join(f"Q: {q}\nA: {a}" for q, a in history)
    return f"Earlier in this conversation:\n{earlier}\n\nQuestion: {question}"
