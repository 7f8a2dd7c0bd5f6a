"""CAS as the paper computes it, and the summaries, flips and tables built on it."""

import pytest

from hypereyes_api.v1 import LatencyMs, Usage
from hypereyes_eval import html
from hypereyes_eval.bench import Answer
from hypereyes_eval.records import Judgement, Record
from hypereyes_eval.report import NO_FLIP, compare, markdown
from hypereyes_eval.scoring import by_category, cas, flips, percentile

# The paper's Table (tab:CAS): method, then (#Tok (k), #Tool, Acc %, CAS) on BCVL and IMEB.
PAPER_TABLE = [
    ("MMSearch-R1", (2.6, 1.71, 19.1, 0.520), (3.4, 1.90, 3.3, 0.013)),
    ("DeepEyes-V2", (24.2, 4.30, 24.8, 0.182), (16.7, 4.71, 18.0, 0.119)),
    ("WebWatcher", (27.4, 4.87, 27.0, 0.191), (22.8, 7.82, 15.3, 0.059)),
    ("VDR", (200.8, 11.72, 53.7, 0.128), (303.4, 12.34, 21.2, 0.014)),
    ("HyperEyes-30B", (8.8, 2.61, 57.9, 2.232), (16.7, 3.13, 46.7, 0.910)),
]


@pytest.mark.parametrize("method, bcvl, imeb", PAPER_TABLE, ids=[r[0] for r in PAPER_TABLE])
def test_cas_reproduces_the_papers_table(
    method: str, bcvl: tuple[float, ...], imeb: tuple[float, ...]
) -> None:
    for tokens_k, tools, acc, expected in (bcvl, imeb):
        assert round(cas(acc / 100, tokens_k, tools), 3) == expected, method


def record(
    id: str,
    *,
    correct: bool | None = True,
    tokens: int = 2000,
    rounds: int = 2,
    category: str | None = None,
    status: str = "completed",
    answer: str | None = "an answer",
    total_ms: float = 1000.0,
    answers: list[Answer] | None = None,
) -> Record:
    ran = status != "error"
    return Record.model_validate(
        {
            "id": id,
            "bench": "b",
            "question": f"question {id}?",
            "answers": answers or ["gold"],
            "category": category,
            "options": {"max_turns": 19, "max_tool_calls": 18, "temperature": 0.0},
            "status": status,
            "error_kind": None if ran else "timeout",
            "answer": answer if ran else None,
            "usage": Usage(prompt_tokens=tokens - 100, completion_tokens=100, total_tokens=tokens)
            if ran
            else None,
            "tool_rounds": rounds if ran else None,
            "tool_invocations": 2 * rounds if ran else None,
            "latency_ms": LatencyMs(total=total_ms, queue=0, policy=0, tools=0, overhead=0)
            if ran
            else None,
            "judgement": Judgement(
                judge="match", correct=correct and ran, f1=1.0 if correct and ran else 0.0
            ),
        }
    )


def test_a_summary_counts_every_item_and_averages_cost_over_finished_runs() -> None:
    results = [
        record("1", tokens=3000, rounds=1, category="a", total_ms=1000),
        record("2", correct=False, tokens=5000, rounds=3, category="a", total_ms=3000),
        record("3", correct=None, category="b", total_ms=2000),
        record("4", status="error", category="b"),
    ]
    whole, a, b = by_category(results)
    assert (whole.label, whole.items, whole.correct, whole.unjudged) == ("all", 4, 1, 1)
    assert whole.acc == 0.25
    assert whole.tokens_k == pytest.approx((3 + 5 + 2) / 3)
    assert whole.t_c == pytest.approx(2.0)
    assert whole.t_s == pytest.approx(4.0)
    assert whole.p50_ms == 2000 and whole.p95_ms == pytest.approx(2900)
    assert whole.failures == {"timeout": 1}
    assert whole.cas == pytest.approx(cas(0.25, 10 / 3, 2.0))
    assert (a.label, a.items, a.acc) == ("a", 2, 0.5)
    assert (b.label, b.items, b.acc) == ("b", 2, 0.0)


def test_percentiles_interpolate() -> None:
    assert percentile([], 50) is None
    assert percentile([5.0], 95) == 5.0
    assert percentile([1.0, 2.0, 3.0, 4.0], 50) == 2.5


def test_flips_are_the_items_judged_differently() -> None:
    before = [record("1"), record("2", correct=False), record("3")]
    after = [record("1"), record("2", answer="better"), record("3", correct=False)]
    flipped = flips(before, after)
    assert [(f.id, f.now_correct) for f in flipped] == [("2", True), ("3", False)]
    assert flipped[0].after == "better"


def test_compare_is_over_shared_items_with_differences() -> None:
    before = [record("1", tokens=2000), record("2", correct=False, tokens=4000)]
    after = [record("1", tokens=1000), record("2", tokens=1000), record("9")]
    metrics = {m[0]: m[1:] for m in compare(before, after).metrics}
    assert metrics["items"][:2] == ("2", "2")
    assert metrics["Acc %"] == ("50.0", "100.0", "+50.0")
    assert metrics["#Tok (k)"] == ("3.00", "1.00", "-2.00")


def test_the_markdown_report_has_a_row_per_category_and_the_flips() -> None:
    before = [record("1", category="x"), record("2", category="y", correct=False)]
    after = [record("1", category="x", correct=False), record("2", category="y")]
    text = markdown(before, other=after)
    rows = [line for line in text.splitlines() if line.startswith("| ")]
    assert [r.split(" | ")[0] for r in rows[1:4]] == ["| all", "| x", "| y"]
    assert "### Items that flipped" in text
    assert "| item | right in | question | this run answered | other answered |" in text
    assert "| 1 | this run | question 1? |" in text and "| 2 | other | question 2? |" in text


def test_a_comparison_names_its_runs_and_says_when_nothing_flipped() -> None:
    names = ("new.jsonl", "before.jsonl")
    before = [record("1", tokens=2000), record("2", correct=False)]
    after = [record("1", tokens=1000), record("2", correct=False)]
    text = markdown(before, other=after, names=names)
    assert "|  | new.jsonl | before.jsonl | before.jsonl − new.jsonl |" in text
    assert NO_FLIP in text and "| item |" not in text  # no empty table
    page = html.page(before, other=after, names=names)
    assert "<th>before.jsonl − new.jsonl</th>" in page and f"<p>{NO_FLIP}</p>" in page
    # A phone's width: scaled to the screen, the tables scroll in their boxes.
    assert '<meta name="viewport" content="width=device-width, initial-scale=1">' in page
    assert page.count('<div class="wide"><table>') == page.count("<table>") == 2
    flipped = markdown(before, other=[record("1", correct=False), record("2")], names=names)
    assert "| 1 | new.jsonl |" in flipped and "| 2 | before.jsonl |" in flipped
