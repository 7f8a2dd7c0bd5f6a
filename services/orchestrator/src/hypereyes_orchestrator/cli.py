"""`python -m hypereyes_orchestrator.cli`: one run in this process, or runs as SFT data.

run --image PATH --question TEXT [--trajectory] [--sft FILE]
    One run against POLICY_URL and SEARCH_URL, without Redis or a worker; prints the
    result as JSON (`--trajectory`: every turn too; `--sft`: append its SFT record).
export RUN_ID [RUN_ID …] [--out FILE]
    Finished runs from REDIS_URL as chat-format JSONL (see `export.py`).
"""

import argparse
import asyncio
import json
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError
from redis.exceptions import RedisError

from hypereyes.redis_client import create_redis
from hypereyes.telemetry import setup_logging
from hypereyes_api.events import Event
from hypereyes_api.runs import RunOptions, RunResult
from hypereyes_orchestrator.client import OrchestratorClient, RunNotFound
from hypereyes_orchestrator.engine import Engine
from hypereyes_orchestrator.export import ExportError, export_run, sft_record
from hypereyes_orchestrator.policy import PolicyClient
from hypereyes_orchestrator.settings import OrchestratorSettings
from hypereyes_search.client import SearchClient


async def _run(
    args: argparse.Namespace, settings: OrchestratorSettings, images: list[bytes]
) -> RunResult:
    policy = PolicyClient(settings)
    async with SearchClient(settings.SEARCH_URL, token=settings.service_token) as search:
        try:
            return await Engine(policy, search).run(args.question, images, _options(args))
        finally:
            await policy.aclose()


async def _submit(
    args: argparse.Namespace, settings: OrchestratorSettings, images: list[bytes]
) -> RunResult:
    redis = create_redis(settings)
    client = OrchestratorClient(redis, ttl_s=settings.ORCH_RUN_TTL_S)
    try:
        run_id = await client.submit(args.question, images, _options(args))
        print(f"submitted {run_id}", file=sys.stderr, flush=True)
        async for event in client.events(run_id):
            print(f"{event.type} {_summary(event.data)}", file=sys.stderr, flush=True)
        return await client.wait(run_id)
    finally:
        await client.aclose()
        await redis.aclose()


def _summary(event: Event) -> str:
    text = event.model_dump_json(exclude={"type"})
    return text if len(text) <= 160 else text[:157] + "…"


def _options(args: argparse.Namespace) -> RunOptions:
    return RunOptions(max_turns=args.max_turns, max_tool_calls=args.max_tool_calls)


async def _export(
    run_ids: list[str], settings: OrchestratorSettings
) -> tuple[list[dict[str, Any]], list[str]]:
    redis = create_redis(settings)
    records, problems = [], []
    try:
        for run_id in run_ids:
            try:
                records.append(await export_run(redis, run_id))
            except ExportError as exc:
                problems.append(str(exc))
    finally:
        await redis.aclose()
    return records, problems


def _jsonl(records: list[dict[str, Any]]) -> str:
    return "".join(json.dumps(record, ensure_ascii=False) + "\n" for record in records)


def _command(args: argparse.Namespace, settings: OrchestratorSettings) -> None:
    if args.command in ("run", "submit"):
        images = [Path(p).read_bytes() for p in args.image]
        command = _run if args.command == "run" else _submit
        result = asyncio.run(command(args, settings, images))
        if args.command == "run" and args.sft:
            with Path(args.sft).open("a", encoding="utf-8") as out:
                out.write(_jsonl([sft_record("local", result.messages, result)]))
        exclude = None if args.trajectory else {"trajectory"}
        print(result.model_dump_json(indent=2, exclude=exclude))
        return
    records, problems = asyncio.run(_export(args.run_ids, settings))
    if args.out:
        Path(args.out).write_text(_jsonl(records), encoding="utf-8")
    else:
        sys.stdout.write(_jsonl(records))
    for problem in problems:
        print(f"skipped {problem}", file=sys.stderr)
    print(f"exported {len(records)} of {len(args.run_ids)} runs", file=sys.stderr)


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m hypereyes_orchestrator.cli")
    commands = parser.add_subparsers(dest="command", required=True)
    submit = commands.add_parser("submit", help="queue a run for the workers and follow it")
    run = commands.add_parser("run", help="one run in this process; prints its result")
    for command in (submit, run):
        command.add_argument("--image", action="append", default=[], help="an image (repeatable)")
        command.add_argument("--question", required=True)
        command.add_argument("--max-turns", type=int, default=9)
        command.add_argument("--max-tool-calls", type=int, default=8)
        command.add_argument("--trajectory", action="store_true", help="print every turn too")
    run.add_argument("--sft", metavar="FILE", help="append the run's SFT record to FILE")
    export = commands.add_parser("export", help="finished runs from Redis as SFT JSONL")
    export.add_argument("run_ids", nargs="+", metavar="RUN_ID")
    export.add_argument("--out", metavar="FILE", help="write here instead of stdout")
    args = parser.parse_args()
    try:
        settings = OrchestratorSettings()
    except ValidationError as exc:
        sys.exit(f"invalid configuration: {exc}")
    setup_logging(settings.LOG_LEVEL)
    try:
        _command(args, settings)
    except (OSError, ValueError, RedisError, RunNotFound) as exc:  # a file, an option, Redis
        sys.exit(f"hypereyes_orchestrator: {exc}")


if __name__ == "__main__":
    main()
