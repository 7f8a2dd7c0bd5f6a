"""The report as one self-contained HTML page: the tables, and plots rendered to PNG by
matplotlib and embedded — accuracy against tokens per item, the t_c histogram, accuracy
per category (each run side by side with `--compare`)."""

import base64
import html
import io
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")  # no display: render to files only

import matplotlib.pyplot as plt
from matplotlib.figure import Figure

from hypereyes_eval.records import Record
from hypereyes_eval.report import COLUMNS, compare, describe, row
from hypereyes_eval.scoring import by_category

_STYLE = """
body { font: 15px/1.45 system-ui, sans-serif; margin: 2rem auto; max-width: 72rem; color: #222 }
table { border-collapse: collapse; margin: 1rem 0 }
th, td { border-bottom: 1px solid #ddd; padding: .3rem .7rem; text-align: right }
th:first-child, td:first-child { text-align: left }
td.text { text-align: left; max-width: 30rem }
.plots { display: flex; flex-wrap: wrap; gap: 1rem }
.plots img { width: 23rem; border: 1px solid #eee }
"""


def _png(figure: Figure) -> str:
    out = io.BytesIO()
    figure.savefig(out, format="png", dpi=110, bbox_inches="tight")
    plt.close(figure)
    return base64.b64encode(out.getvalue()).decode()


def _accuracy_vs_tokens(runs: Sequence[tuple[str, Sequence[Record]]]) -> str:
    """Each item: its tokens, and whether it was right (jittered so points don't hide)."""
    figure, axes = plt.subplots(figsize=(5, 3.4))
    for offset, (label, results) in enumerate(runs):
        ran = [r for r in results if r.usage is not None]
        xs = [r.usage.total_tokens / 1000 for r in ran if r.usage]
        ys = [
            float(r.correct) + 0.04 * ((i * 7919) % 11 - 5) / 5 + 0.02 * offset
            for i, r in enumerate(ran)
        ]
        axes.scatter(xs, ys, s=18, alpha=0.6, label=label)
    axes.set_yticks([0, 1], ["wrong", "right"])
    axes.set_xlabel("tokens per item (thousands)")
    axes.set_title("Accuracy against tokens")
    if len(runs) > 1:
        axes.legend()
    return _png(figure)


def _tool_rounds(runs: Sequence[tuple[str, Sequence[Record]]]) -> str:
    figure, axes = plt.subplots(figsize=(5, 3.4))
    rounds = [[r.tool_rounds or 0 for r in results if r.usage] for _, results in runs]
    top = max((max(x) for x in rounds if x), default=0)
    axes.hist(rounds, bins=range(top + 2), align="left", label=[label for label, _ in runs])
    axes.set_xlabel("tool-call rounds per item (t_c)")
    axes.set_ylabel("items")
    axes.set_title("Tool-call rounds")
    if len(runs) > 1:
        axes.legend()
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
    axes.set_xlabel("accuracy (%)")
    axes.set_xlim(0, 100)
    axes.set_title("Accuracy per category")
    if len(runs) > 1:
        axes.legend()
    return _png(figure)


def _table(header: Sequence[str], rows: Sequence[Sequence[str | None]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(v or '–')}</td>" for v in r) + "</tr>" for r in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def page(results: Sequence[Record], *, other: Sequence[Record] | None = None) -> str:
    runs: list[tuple[str, Sequence[Record]]] = [("this run", results)]
    parts = [
        f"<h1>{html.escape(describe(results))}</h1>",
        _table(COLUMNS, [row(s) for s in by_category(results)]),
    ]
    if other is not None:
        runs.append(("other", other))
        comparison = compare(results, other)
        parts += [
            f"<h2>Compared with {html.escape(describe(other))}</h2>",
            _table(("", "this run", "other", "other − this"), comparison.metrics),
            "<h3>Items that flipped</h3>",
            _table(
                ("item", "now", "question", "this run answered", "other answered"),
                [
                    (f.id, "right" if f.now_correct else "wrong", f.question, f.before, f.after)
                    for f in comparison.flips
                ],
            ),
        ]
    plots = [_accuracy_vs_tokens(runs), _tool_rounds(runs), _categories(runs)]
    images = "".join(f'<img alt="plot" src="data:image/png;base64,{p}">' for p in plots if p)
    parts.append(f'<h2>Plots</h2><div class="plots">{images}</div>')
    return (
        '<!doctype html><html lang="en"><meta charset="utf-8">'
        f"<title>{html.escape(describe(results))}</title><style>{_STYLE}</style>"
        f"<body>{''.join(parts)}</body></html>\n"
    )
