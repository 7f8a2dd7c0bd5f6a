"""Replay assistant turns from a JSONL file, for exact tests and load tests.

Each line: `{"question": "...", "turns": ["<reason>…</reason><tool_call>…</tool_call>", …]}`.
The question is the text of the first user message; the turn played is the one after the
assistant turns already in the conversation. A question the script doesn't have is a 400,
or, beside the heuristic policy (`SIM_POLICY=heuristic` with `SIM_SCRIPT`), the
heuristic's.
"""

import json
from pathlib import Path

from pydantic import BaseModel, ValidationError

from hypereyes.openai_chat import VLLMChatRequest
from hypereyes_policy_sim.policies import Policy, PolicyError


class ScriptLine(BaseModel):
    question: str
    turns: list[str]


class ScriptPolicy:
    def __init__(self, path: Path, otherwise: Policy | None = None) -> None:
        """`otherwise`: the policy for questions the script doesn't have (else a 400)."""
        self._otherwise = otherwise
        self._turns: dict[str, list[str]] = {}
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            if not line.strip():
                continue
            try:
                entry = ScriptLine.model_validate(json.loads(line))
            except (ValueError, ValidationError) as exc:
                raise ValueError(
                    f"{path.name} line {number}: not a {{question, turns}} object"
                ) from exc
            self._turns[entry.question.strip()] = entry.turns

    def next_turn(self, request: VLLMChatRequest) -> str:
        user = next((m for m in request.messages if m.role == "user"), None)
        question = user.text().strip() if user else ""
        turns = self._turns.get(question)
        if turns is None and self._otherwise is not None:
            return self._otherwise.next_turn(request)
        if turns is None:
            raise PolicyError(f"the script has no question {question[:80]!r}")
        played = sum(m.role == "assistant" for m in request.messages)
        if played >= len(turns):
            raise PolicyError(
                f"the script has {len(turns)} turns for this question; turn {played + 1} asked"
            )
        return turns[played]
