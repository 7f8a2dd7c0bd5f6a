"""`hypereyes eval run | judge | report`: a benchmark through a deployment, judged, reported.

hypereyes eval run demo/bench/demo.jsonl --out results.jsonl          # the local stack
hypereyes eval judge results.jsonl --judge-url URL --judge-model M    # judge again
hypereyes eval report results.jsonl --compare before.jsonl            # tables, plots
hypereyes eval recordings                                             # recorded namespaces
hypereyes eval forget eval-demo                                       # delete one
"""

import argparse
import asyncio
import os
import sys
from pathlib import Path
from typing import get_args

import httpx
from pydantic import ValidationError
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from hypereyes_cli.ask import AskError, api_key
from hypereyes_eval import records
from hypereyes_eval.bench import FORMATS, load
from hypereyes_eval.judges import Judge
from hypereyes_eval.judges.match import MatchJudge
from hypereyes_eval.report import NAMES, markdown, print_report
from hypereyes_eval.runner import (
    BudgetName,
    Evaluation,
    EvaluationError,
    Target,
    ask_options,
    rejudge,
)
from hypereyes_search.api import CacheControl

LOCAL_URL = "http://127.0.0.1:8080"
WIDTH = 120
"""Of output that is not a terminal (a file, a pipe), where rich would wrap at 80."""
console = Console(stderr=True, width=None if sys.stderr.isatty() else WIDTH)
"""Progress and messages; the tables go to stdout (`_tables`)."""


def _tables() -> Console:
    return Console(width=None if sys.stdout.isatty() else WIDTH)


class EvalError(Exception):
    """What went wrong, for the user."""


def add_parser(commands: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    parser = commands.add_parser("eval", help="evaluate a deployment on a benchmark")
    verbs = parser.add_subparsers(dest="verb", required=True)
    run = verbs.add_parser("run", help="ask every item of a benchmark, judge, report")
    run.add_argument("bench", type=Path, help="JSONL, a JSON array or Parquet")
    run.add_argument("--format", choices=FORMATS, help="default: from the file")
    run.add_argument("--images-root", type=Path, help="default: the benchmark's folder")
    run.add_argument("--out", type=Path, required=True, help="results JSONL (resumed if there)")
    run.add_argument("--base-url", default=os.environ.get("HYPEREYES_URL", LOCAL_URL))
    run.add_argument("--api-key", help="default: HYPEREYES_API_KEY, or `hypereyes up`'s key")
    run.add_argument("--concurrency", type=positive, default=8, help="items asked at once")
    run.add_argument(
        "--budget",
        choices=list(get_args(BudgetName)),
        default="paper-eval",
        help="paper-eval: 18 tool calls / 19 turns (the paper's evaluation); "
        "training: 8 / 9 (its training)",
    )
    run.add_argument("--max-turns", type=int, help="instead of the budget's")
    run.add_argument("--max-tool-calls", type=int, help="instead of the budget's")
    run.add_argument("--temperature", type=float, default=0.0)
    run.add_argument("--seed", type=int)
    run.add_argument("--timeout", type=float, default=600.0, help="seconds per item")
    run.add_argument("--limit", type=positive, help="only the first N items")
    cache = run.add_mutually_exclusive_group()
    cache.add_argument("--record", action="store_true", help="keep every search for --replay")
    cache.add_argument(
        "--replay", action="store_true", help="searches from a --record only: none upstream"
    )
    run.add_argument("--namespace", help="the recorded searches' (default: eval-BENCH)")
    _judge_arguments(run)
    judge = verbs.add_parser("judge", help="judge a results file again, in place")
    judge.add_argument("results", type=Path)
    _judge_arguments(judge)
    judge.add_argument("--concurrency", type=positive, default=8, help="items judged at once")
    report = verbs.add_parser("report", help="tables and plots of a results file")
    report.add_argument("results", type=Path)
    report.add_argument("--compare", type=Path, help="another results file, side by side")
    report.add_argument("--markdown", type=Path, help="default: RESULTS with .md")
    report.add_argument("--html", type=Path, help="default: RESULTS with .html")
    listed = verbs.add_parser("recordings", help="the namespaces this key recorded (--record)")
    forget = verbs.add_parser(
        "forget", help="delete a recorded namespace: its searches, and their bytes stored"
    )
    forget.add_argument("namespace", help="as `hypereyes eval recordings` lists it")
    for verb in (listed, forget):
        verb.add_argument("--base-url", default=os.environ.get("HYPEREYES_URL", LOCAL_URL))
        verb.add_argument("--api-key", help="default: HYPEREYES_API_KEY, or `hypereyes up`'s key")


def positive(text: str) -> int:
    """An argparse type: a whole number of at least 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not at least 1")
    return value


def _judge_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--judge",
        choices=["match", "llm"],
        help="match: offline exact match / containment and F1 (the default without "
        "--judge-model); llm: the paper's judge prompt to --judge-model",
    )
    parser.add_argument("--judge-url", help="an OpenAI-compatible API (…/v1)")
    parser.add_argument("--judge-model")
    parser.add_argument("--judge-key", help="default: HYPEREYES_JUDGE_API_KEY")


def main(args: argparse.Namespace) -> None:
    try:
        if args.verb == "run":
            asyncio.run(_run(args))
        elif args.verb == "judge":
            asyncio.run(_judge(args))
        elif args.verb in ("recordings", "forget"):
            _recordings(args)
        else:
            _report(args)
    except (EvalError, EvaluationError, AskError, records.ResultsError) as exc:
        raise SystemExit(f"hypereyes eval {args.verb}: {exc}") from None
    except KeyboardInterrupt:
        raise SystemExit(
            "hypereyes eval: interrupted; what finished is kept: the same command resumes"
        ) from None


def _make_judge(args: argparse.Namespace) -> Judge:
    kind = args.judge or ("llm" if args.judge_model else "match")
    if kind == "match":
        return MatchJudge()
    if not args.judge_url or not args.judge_model:
        raise EvalError("--judge llm needs --judge-url and --judge-model")
    from hypereyes_eval.judges.llm import LLMJudge  # here: the openai SDK is slow to import

    key = args.judge_key or os.environ.get("HYPEREYES_JUDGE_API_KEY")
    return LLMJudge(args.judge_url, args.judge_model, api_key=key)


def _progress() -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[stats]}"),
        console=console,
    )


async def _run(args: argparse.Namespace) -> None:
    try:
        bench = load(args.bench, args.format, images_root=args.images_root)
    except OSError as exc:
        raise EvalError(f"can't read the benchmark: {exc}") from None
    for problem in bench.problems:
        console.print(f"[yellow]{args.bench}: {problem} — skipped[/]")
    if args.limit is not None:
        bench.items = bench.items[: args.limit]
    cache = None
    try:
        if args.record or args.replay:
            namespace = args.namespace or f"eval-{bench.name}"
            cache = CacheControl(mode="record" if args.record else "replay", namespace=namespace)
        options = ask_options(
            args.budget,
            max_turns=args.max_turns,
            max_tool_calls=args.max_tool_calls,
            temperature=args.temperature,
            seed=args.seed,
            timeout_s=args.timeout,
            cache=cache,
        )
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"])
        raise EvalError(f"{where}: {first['msg']} (input: {first['input']!r})") from None
    key = api_key(args.api_key, flag="--api-key")
    target = Target(args.base_url, key, args.concurrency, args.timeout)
    judge = _make_judge(args)
    evaluation = Evaluation(bench, target, options, judge, args.out)
    pending = evaluation.pending()
    console.print(
        f"{bench.name}: asking {len(pending)} items (of {len(bench.items)}; "
        f"{len(bench.items) - len(pending)} already in {args.out}) at {args.base_url}, "
        f"{args.concurrency} at once\nbudget {args.budget}: max_tool_calls "
        f"{options.max_tool_calls}, max_turns {options.max_turns} · temperature "
        f"{options.temperature:g} · judge {judge.name}"
    )
    if pending:
        with _progress() as progress:
            task = progress.add_task("asking", total=len(pending), stats="")
            evaluation.on_record = lambda _, tally: progress.update(
                task, advance=1, stats=tally.line()
            )
            await evaluation.run(pending)
    await judge.aclose()
    print_report(records.read(args.out), _tables())
    console.print(f"results: {args.out} · tables and plots: hypereyes eval report {args.out}")


async def _judge(args: argparse.Namespace) -> None:
    results = records.read(args.results)
    if not results:
        raise EvalError(f"{args.results} has no results")
    judge = _make_judge(args)
    with _progress() as progress:
        task = progress.add_task(f"judging ({judge.name})", total=len(results), stats="")
        await rejudge(
            judge,
            results,
            concurrency=args.concurrency,
            on_record=lambda _: progress.update(task, advance=1),
        )
    await judge.aclose()
    records.rewrite(args.results, results)
    print_report(results, _tables())


def _recordings(args: argparse.Namespace) -> None:
    key = api_key(args.api_key, flag="--api-key")
    headers = {"Authorization": f"Bearer {key}"}
    path = "/v1/recordings" + (f"/{args.namespace}" if args.verb == "forget" else "")
    try:
        with httpx.Client(base_url=args.base_url, headers=headers, timeout=60) as http:
            answer = http.request("DELETE" if args.verb == "forget" else "GET", path)
    except httpx.HTTPError as exc:
        raise EvalError(f"can't reach {args.base_url}: {exc}") from None
    if answer.status_code != 200:
        raise EvalError(f"{answer.status_code}: {_message(answer)}")
    if args.verb == "forget":
        gone = answer.json()
        print(
            f"forgot the recorded namespace {args.namespace!r}: {gone['searches']} searches, "
            f"{gone['bytes'] / 1e6:.2f} MB freed"
        )
        return
    found = answer.json()["recordings"]
    if not found:
        print("this key has no recorded namespaces")
    for recording in found:
        print(
            f"{recording['namespace']}\t{recording['searches']} searches\t"
            f"{recording['bytes'] / 1e6:.2f} MB"
        )


def _message(answer: httpx.Response) -> str:
    try:
        return str(answer.json()["error"]["message"])
    except (ValueError, KeyError, TypeError):
        return answer.text[:300]


def _names(results: Path, other: Path) -> tuple[str, str]:
    """What a comparison calls the two runs: their files' names (their paths, if those are
    the same)."""
    if results.name != other.name:
        return results.name, other.name
    return str(results), str(other)


def _report(args: argparse.Namespace) -> None:
    from hypereyes_eval import html  # here: matplotlib is slow to import

    results = records.read(args.results)
    if not results:
        raise EvalError(f"{args.results} has no results")
    other = records.read(args.compare) if args.compare else None
    if args.compare and not other:
        raise EvalError(f"{args.compare} has no results")
    names = _names(args.results, args.compare) if args.compare else NAMES
    print_report(results, _tables(), other=other, names=names)
    md = args.markdown or args.results.with_suffix(".md")
    page = args.html or args.results.with_suffix(".html")
    md.write_text(markdown(results, other=other, names=names), encoding="utf-8")
    page.write_text(html.page(results, other=other, names=names), encoding="utf-8")
    console.print(f"wrote {md} and {page}")
