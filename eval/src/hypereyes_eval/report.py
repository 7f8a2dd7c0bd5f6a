"""A results file as tables: per category, and two runs side by side (`--compare`).

The same rows go to the terminal (rich), to markdown and to the HTML page (`html`)."""

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

from rich import box
from rich.console import Console
from rich.table import Table

from hypereyes_eval.records import Record
from hypereyes_eval.runner import BUDGETS
from hypereyes_eval.scoring import Flip, Summary, by_category, flips

COLUMNS = (
    "",
    "items",
    "Acc %",
    "F1",
    "#Tok (k)",
    "t_c",
    "t_s",
    "CAS",
    "p50 s",
    "p95 s",
    "not completed",
)


def _number(value: float | None, digits: int) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _seconds(ms: float | None) -> str:
    return "–" if ms is None else f"{ms / 1000:.2f}"


def row(summary: Summary) -> list[str]:
    failures = ", ".join(f"{kind} {n}" for kind, n in summary.failures.items()) or "–"
    unjudged = f" ({summary.unjudged} unjudged)" if summary.unjudged else ""
    return [
        summary.label,
        str(summary.items),
        f"{summary.acc * 100:.1f}{unjudged}",
        _number(summary.f1, 3),
        _number(summary.tokens_k, 2),
        _number(summary.t_c, 2),
        _number(summary.t_s, 2),
        _number(summary.cas, 3),
        _seconds(summary.p50_ms),
        _seconds(summary.p95_ms),
        failures,
    ]


def describe(results: Sequence[Record]) -> str:
    """One line: the benchmark, the budget, the judge."""
    if not results:
        return "no results"
    first = results[0]
    options = first.options
    turns, calls = options.get("max_turns"), options.get("max_tool_calls")
    preset = next((n for n, b in BUDGETS.items() if b == (turns, calls)), "custom")
    judges = sorted({r.judgement.judge for r in results if r.judgement})
    cache = options.get("search_cache")
    replay = f" · search cache {cache['mode']} ({cache['namespace']})" if cache else ""
    return (
        f"{first.bench}: {len(results)} items · budget {preset} ({_calls(calls)}, "
        f"{turns} turns) · temperature {options.get('temperature', 0):g} · judge "
        f"{', '.join(judges) or 'none'}{replay}"
    )


def _calls(n: object) -> str:
    return f"{n} tool call" if n == 1 else f"{n} tool calls"


@dataclass(frozen=True)
class Comparison:
    metrics: list[tuple[str, str, str, str]]
    """(metric, first, second, second minus first)."""
    flips: list[Flip]


_COMPARED: tuple[tuple[str, Callable[[Summary], float | None], int], ...] = (
    ("Acc %", lambda s: s.acc * 100, 1),
    ("F1", lambda s: s.f1, 3),
    ("#Tok (k)", lambda s: s.tokens_k, 2),
    ("t_c", lambda s: s.t_c, 2),
    ("t_s", lambda s: s.t_s, 2),
    ("CAS", lambda s: s.cas, 3),
    ("p50 s", lambda s: None if s.p50_ms is None else s.p50_ms / 1000, 2),
    ("p95 s", lambda s: None if s.p95_ms is None else s.p95_ms / 1000, 2),
)


def compare(first: Sequence[Record], second: Sequence[Record]) -> Comparison:
    """The two runs over the items they share."""
    shared = {r.id for r in first} & {r.id for r in second}
    a = by_category([r for r in first if r.id in shared])[0]
    b = by_category([r for r in second if r.id in shared])[0]
    metrics = [("items", str(a.items), str(b.items), "")]
    for name, value, digits in _COMPARED:
        x, y = value(a), value(b)
        delta = "–" if x is None or y is None else f"{y - x:+.{digits}f}"
        metrics.append((name, _number(x, digits), _number(y, digits), delta))
    return Comparison(metrics, flips(first, second))


NAMES = ("this run", "other")
"""What a comparison calls its two runs when nothing better is known (their files' names)."""


def compared_columns(names: tuple[str, str]) -> tuple[str, ...]:
    """The side-by-side table's header: the metric, each run, the second less the first."""
    first, second = names
    return ("", first, second, f"{second} − {first}")


def flip_columns(names: tuple[str, str]) -> tuple[str, ...]:
    """The flipped items' header: the item, which run was right, the question, each run's
    answer."""
    first, second = names
    return ("item", "right in", "question", f"{first} answered", f"{second} answered")


def flip_row(flip: Flip, names: tuple[str, str]) -> tuple[str, str, str, str | None, str | None]:
    return (
        flip.id,
        names[1] if flip.now_correct else names[0],
        flip.question,
        flip.before,
        flip.after,
    )


def print_report(
    results: Sequence[Record],
    console: Console,
    *,
    other: Sequence[Record] | None = None,
    names: tuple[str, str] = NAMES,
) -> None:
    console.print(describe(results))
    table = _terminal(COLUMNS, text=("", "not completed"))
    for summary in by_category(results):
        table.add_row(*row(summary))
    console.print(table)
    if other is None:
        return
    comparison = compare(results, other)
    console.print(f"compared with {describe(other)}")
    side = _terminal(compared_columns(names), text=("",))
    for metric in comparison.metrics:
        side.add_row(*metric)
    console.print(side)
    _print_flips(comparison.flips, console, names)


def _terminal(columns: Sequence[str], *, text: Sequence[str] | None = None) -> Table:
    """A table whose columns are right-aligned numbers, but those in `text` (default: all)."""
    table = Table(box=box.SIMPLE_HEAD)
    for name in columns:
        table.add_column(name, justify="left" if text is None or name in text else "right")
    return table


def _print_flips(flipped: list[Flip], console: Console, names: tuple[str, str]) -> None:
    if not flipped:
        console.print(NO_FLIP)
        return
    table = _terminal(flip_columns(names))
    for flip in flipped:
        table.add_row(*(cell or "–" for cell in flip_row(flip, names)))
    console.print(table)


NO_FLIP = "No item flipped: both runs were right, or both wrong, on every item they share."


def markdown(
    results: Sequence[Record],
    *,
    other: Sequence[Record] | None = None,
    names: tuple[str, str] = NAMES,
) -> str:
    lines = [f"# {describe(results)}", "", *_md_table(COLUMNS, map(row, by_category(results)))]
    if other is not None:
        comparison = compare(results, other)
        lines += ["", f"## Compared with {describe(other)}", ""]
        lines += _md_table(compared_columns(names), comparison.metrics)
        lines += ["", "### Items that flipped", ""]
        if not comparison.flips:
            lines.append(NO_FLIP)
        else:
            lines += _md_table(flip_columns(names), (flip_row(f, names) for f in comparison.flips))
    return "\n".join(lines) + "\n"


def _md_table(header: Sequence[str], rows: Iterable[Sequence[str | None]]) -> list[str]:
    def cell(value: str | None) -> str:
        return (value or "–").replace("|", "\\|").replace("\n", " ")

    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return out
