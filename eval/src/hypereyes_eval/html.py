"""The report as one self-contained HTML page: the tables, and plots rendered to PNG by
matplotlib and embedded — accuracy against tokens per item, the t_c histogram, accuracy
per category (each run side by side with `--compare`)."""

import base64
import html
import io
from collections import Counter
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")  # no display: render to files only

import matplotlib.pyplot as plt
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from hypereyes_eval.records import Record
from hypereyes_eval.report import (
    COLUMNS,
    NAMES,
    NO_FLIP,
    compare,
    compared_columns,
    describe,
    flip_columns,
    flip_row,
    row,
)
from hypereyes_eval.scoring import by_category

_STYLE = """
body { font: 15px/1.45 system-ui, sans-serif; margin: 2rem auto; max-width: 72rem; color: #222 }
table { border-collapse: collapse; margin: 1rem 0 }
th, td { border-bottom: 1px solid #ddd; padding: .3rem .7rem; text-align: right }
th:first-child, td:first-child { text-align: left }
td.text { text-align: left; max-width: 30rem }
.plots { display: flex; flex-wrap: wrap; gap: 1rem }
.plots img { max-width: 100%; height: auto }
.wide { overflow-x: auto }
@media (max-width: 40rem) { body { margin: 1rem; font-size: 14px } }
.plots img { width: 23rem; border: 1px solid #eee }
"""


def _png(figure: Figure) -> str:
    out = io.BytesIO()
    figure.savefig(out, format="png", dpi=110, bbox_inches="tight")
    plt.close(figure)
    return base64.b64encode(out.getvalue()).decode()


def _label(
    axes: Axes, title: str, x: str, y: str | None, runs: Sequence[tuple[str, object]]
) -> None:
    """Title and axes; a legend when there is more than one run to tell apart, under the
    plot (inside, it covered bars and points)."""
    axes.set_title(title)
    axes.set_xlabel(x)
    if y is not None:
        axes.set_ylabel(y)
    if len(runs) > 1:
        below = (0.5, -0.18 if x else -0.1)
        axes.legend(loc="upper center", bbox_to_anchor=below, ncols=len(runs), frameon=False)


def _accuracy_vs_tokens(runs: Sequence[tuple[str, Sequence[Record]]]) -> str:
    """Each item at its tokens, right (100) or wrong (0), jittered so points don't hide;
    the line is the accuracy of each fifth of the items, fewest tokens first."""
    figure, axes = plt.subplots(figsize=(5, 3.4))
    for offset, (label, results) in enumerate(runs):
        ran = sorted(
            ((r.usage.total_tokens / 1000, r.correct) for r in results if r.usage),
            key=lambda point: point[0],
        )
        jitter = [4 * ((i * 7919) % 11 - 5) / 5 + 2 * offset for i in range(len(ran))]
        points = axes.scatter(
            [x for x, _ in ran],
            [100 * right + j for (_, right), j in zip(ran, jitter, strict=True)],
            s=16,
            alpha=0.45,
            label=label,
        )
        bins = [ran[i * len(ran) // 5 : (i + 1) * len(ran) // 5] for i in range(5)]
        bins = [b for b in bins if b]
        axes.plot(
            [sum(x for x, _ in b) / len(b) for b in bins],
            [100 * sum(right for _, right in b) / len(b) for b in bins],
            marker="o",
            color=points.get_facecolor()[0],
        )
    axes.set_ylim(-10, 110)
    _label(axes, "Accuracy against tokens", "tokens per item (thousands)", "accuracy (%)", runs)
    return _png(figure)


def _tool_rounds(runs: Sequence[tuple[str, Sequence[Record]]]) -> str:
    """How many items took each number of tool-call rounds (t_c), runs side by side."""
    figure, axes = plt.subplots(figsize=(5, 3.4))
    counts = [Counter(r.tool_rounds or 0 for r in results if r.usage) for _, results in runs]
    top = max((max(c) for c in counts if c), default=0)
    width = 0.8 / len(runs)
    for i, ((label, _), count) in enumerate(zip(runs, counts, strict=True)):
        rounds = range(top + 1)
        offset = (i - (len(runs) - 1) / 2) * width
        axes.bar([t + offset for t in rounds], [count[t] for t in rounds], width, label=label)
    axes.set_xticks(range(top + 1))
    _label(axes, "Tool-call rounds", "tool-call rounds per item (t_c)", "items", runs)
    return _png(figure)


def _categories(runs: Sequence[tuple[str, Sequence[Record]]]) -> str | None:
    per_run = [{s.label: s.acc * 100 for s in by_category(results)[1:]} for _, results in runs]
    names = sorted(set().union(*per_run))
    if not names:
        return None
    figure, axes = plt.subplots(figsize=(5, 0.5 + 0.45 * len(names) * len(runs)))
    height = 0.8 / len(runs)
    for i, ((label, _), accuracy) in enumerate(zip(runs, per_run, strict=True)):
        axes.barh(
            [n + i * height for n in range(len(names))],
            [accuracy.get(name, 0.0) for name in names],
            height=height,
            label=label,
        )
    axes.set_yticks([n + height * (len(runs) - 1) / 2 for n in range(len(names))], names)
    axes.set_xlim(0, 100)
    _label(axes, "Accuracy per category", "accuracy (%)", None, runs)
    return _png(figure)


def _table(header: Sequence[str], rows: Sequence[Sequence[str | None]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(v or '–')}</td>" for v in r) + "</tr>" for r in rows
    )
    # In a box of its own that scrolls: a long question widens the table, not the page.
    return f'<div class="wide"><table><tr>{head}</tr>{body}</table></div>'


def page(
    results: Sequence[Record],
    *,
    other: Sequence[Record] | None = None,
    names: tuple[str, str] = NAMES,
) -> str:
    runs: list[tuple[str, Sequence[Record]]] = [(names[0], results)]
    parts = [
        f"<h1>{html.escape(describe(results))}</h1>",
        _table(COLUMNS, [row(s) for s in by_category(results)]),
    ]
    if other is not None:
        runs.append((names[1], other))
        comparison = compare(results, other)
        flipped = [flip_row(f, names) for f in comparison.flips]
        parts += [
            f"<h2>Compared with {html.escape(describe(other))}</h2>",
            _table(compared_columns(names), comparison.metrics),
            "<h3>Items that flipped</h3>",
            _table(flip_columns(names), flipped) if flipped else f"<p>{NO_FLIP}</p>",
        ]
    plots = [_accuracy_vs_tokens(runs), _tool_rounds(runs), _categories(runs)]
    images = "".join(f'<img alt="plot" src="data:image/png;base64,{p}">' for p in plots if p)
    parts.append(f'<h2>Plots</h2><div class="plots">{images}</div>')
    return (
        '<!doctype html><html lang="en"><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{html.escape(describe(results))}</title><style>{_STYLE}</style>"
        f"<body>{''.join(parts)}</body></html>\n"
    )
