"""Accuracy, cost and the paper's Cost-Aware Score, over a results file and per category.

    CAS = Acc² × 100 / (N_tok + 2·N_tool + 1)

with Acc in [0, 1], N_tok the mean tokens per item in thousands and N_tool the mean
sequential tool-call rounds (t_c), as in the paper's Table (BCVL, IMEB). Accuracy counts
every item: one that failed, or that the judge could not decide, is not correct. Costs
average over the items whose run finished (those with usage).
"""

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

from hypereyes_eval.records import Record


def cas(acc: float, tokens_k: float, tool_rounds: float) -> float:
    """The Cost-Aware Score: `acc` in [0, 1], `tokens_k` thousands of tokens per item,
    `tool_rounds` tool-call rounds per item."""
    return acc**2 * 100 / (tokens_k + 2 * tool_rounds + 1)


def percentile(values: Sequence[float], q: float) -> float | None:
    """The `q`-th percentile (0–100), linearly interpolated; None for no values."""
    if not values:
        return None
    ordered = sorted(values)
    rank = (len(ordered) - 1) * q / 100
    low, high = math.floor(rank), math.ceil(rank)
    return ordered[low] + (ordered[high] - ordered[low]) * (rank - low)


def _mean(values: Sequence[float]) -> float | None:
    return sum(values) / len(values) if values else None


@dataclass(frozen=True)
class Summary:
    label: str
    items: int
    correct: int
    unjudged: int
    f1: float | None
    tokens_k: float | None
    t_c: float | None
    t_s: float | None
    p50_ms: float | None
    p95_ms: float | None
    failures: dict[str, int] = field(default_factory=dict)
    """Items that did not complete: by run status, or by error kind."""

    @property
    def acc(self) -> float:
        """Of all items, in [0, 1]."""
        return self.correct / self.items if self.items else 0.0

    @property
    def cas(self) -> float | None:
        if self.tokens_k is None or self.t_c is None:
            return None
        return cas(self.acc, self.tokens_k, self.t_c)


def summarize(label: str, records: Sequence[Record]) -> Summary:
    ran = [r for r in records if r.usage is not None]
    f1s = [f for r in records if r.judgement and (f := r.judgement.f1) is not None]
    latencies = [r.latency_ms.total for r in records if r.latency_ms is not None]
    failures = Counter(
        r.error_kind or r.status if r.status == "error" else r.status
        for r in records
        if r.status != "completed"
    )
    return Summary(
        label=label,
        items=len(records),
        correct=sum(r.correct for r in records),
        unjudged=sum(r.judgement is None or r.judgement.correct is None for r in records),
        f1=_mean(f1s),
        tokens_k=_mean([r.usage.total_tokens / 1000 for r in ran if r.usage]),
        t_c=_mean([r.tool_rounds or 0 for r in ran]),
        t_s=_mean([r.tool_invocations or 0 for r in ran]),
        p50_ms=percentile(latencies, 50),
        p95_ms=percentile(latencies, 95),
        failures=dict(sorted(failures.items())),
    )


def by_category(records: Sequence[Record]) -> list[Summary]:
    """The whole run first, then each category (when the benchmark has them), by name."""
    categories = sorted({r.category for r in records if r.category})
    return [
        summarize("all", records),
        *(summarize(c, [r for r in records if r.category == c]) for c in categories),
    ]


@dataclass(frozen=True)
class Flip:
    id: str
    question: str
    before: str | None
    after: str | None
    now_correct: bool


def flips(before: Sequence[Record], after: Sequence[Record]) -> list[Flip]:
    """Items of both runs judged differently, in the first run's order."""
    later = {r.id: r for r in after}
    return [
        Flip(r.id, r.question, r.answer, later[r.id].answer, later[r.id].correct)
        for r in before
        if r.id in later and r.correct != later[r.id].correct
    ]
