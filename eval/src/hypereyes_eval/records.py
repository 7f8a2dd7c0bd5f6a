"""The results file: one JSON record per asked item, appended as each finishes.

A record holds the item (question, gold answers, category), how it was asked (`options`,
the same for every record of a file), what came back — the run's status, answer, usage,
`tool_rounds` (t_c), `tool_invocations` (t_s), latency split and trajectory, or the error
that stopped it — and the judge's verdict. A later record of the same id replaces an
earlier one (a re-asked transient failure, a re-judged file).
"""

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, ValidationError

from hypereyes_api.runs import TurnRecord
from hypereyes_api.v1 import LatencyMs, RunStatus, Usage
from hypereyes_eval.bench import Answer

ErrorKind = Literal["image", "refused", "timeout", "unreachable", "server"]
TRANSIENT: frozenset[ErrorKind] = frozenset({"timeout", "unreachable", "server"})
"""Errors a resumed evaluation asks again; the others would only fail the same way."""


class Judgement(BaseModel):
    judge: str
    """`match`, or `llm:<model>`."""
    correct: bool | None
    """None: the judge could not decide (its error says why)."""
    f1: float | None = None
    """Token F1 against the closest gold answer, as MMSearch scores it."""
    extracted_final_answer: str | None = None
    reasoning: str | None = None
    confidence: int | None = None
    raw: list[str] = Field(default_factory=list)
    """The LLM judge's replies, every attempt's."""
    error: str | None = None


class Record(BaseModel):
    id: str
    bench: str
    question: str
    answers: list[Answer]
    category: str | None = None
    options: dict[str, Any]
    """What every item was asked with (`/v1/ask`'s options)."""
    status: RunStatus | Literal["error"]
    error: str | None = None
    error_kind: ErrorKind | None = None
    http_status: int | None = None
    run_id: str | None = None
    answer: str | None = None
    usage: Usage | None = None
    tool_rounds: int | None = None
    tool_invocations: int | None = None
    latency_ms: LatencyMs | None = None
    asks: int = 1
    """Requests it took (429s and 503s retried)."""
    trajectory: list[TurnRecord] | None = None
    judgement: Judgement | None = None

    @property
    def done(self) -> bool:
        """Finished for good: a resumed evaluation does not ask it again."""
        return self.error_kind not in TRANSIENT

    @property
    def correct(self) -> bool:
        return bool(self.judgement and self.judgement.correct)


class ResultsError(Exception):
    """A results file that can't be used as asked."""


def read(path: Path) -> list[Record]:
    """The latest record of each id, in first-seen order. A torn last line (the process
    was killed while writing it) is ignored; any other unreadable line is an error."""
    if not path.exists():
        return []
    latest: dict[str, Record] = {}
    data = path.read_bytes()
    lines = data.decode("utf-8").splitlines()
    torn = not data.endswith(b"\n")
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = Record.model_validate_json(line)
        except ValidationError as exc:
            if number == len(lines) and torn:
                continue
            why = exc.errors()[0]["msg"]
            raise ResultsError(f"{path}:{number}: not a result record ({why})") from None
        latest[record.id] = record
    return list(latest.values())


class Appender:
    """Appends records, each one line written and flushed whole."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists() and path.stat().st_size:
            with path.open("r+b") as existing:
                existing.seek(-1, os.SEEK_END)
                if existing.read(1) != b"\n":  # a torn last line: dropped, never asked
                    existing.truncate(path.read_bytes().rfind(b"\n") + 1)
        self._file = path.open("a", encoding="utf-8")

    def write(self, record: Record) -> None:
        self._file.write(record.model_dump_json(exclude_none=True) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def rewrite(path: Path, records: Iterable[Record]) -> None:
    """Replace the file with `records`, atomically (a re-judged file)."""
    fd, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w", encoding="utf-8") as out:
        for record in records:
            out.write(record.model_dump_json(exclude_none=True) + "\n")
    os.replace(temporary, path)
