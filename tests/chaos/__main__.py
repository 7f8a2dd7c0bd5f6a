"""`python -m tests.chaos` (`make chaos`): the reliability campaign. For each seed: draw
the fault schedule and the asks, print the schedule, start the stack, let the clients ask
while the faults happen, wait for every run to end, then check the whole history and
print the checker's table. Exits 1 when a goal was missed for any seed.

Replay a seed with `make chaos SEEDS=7` (and the same `CHAOS_ARGS`): the same schedule and
the same asks at the same times; the processes' own timings differ from run to run."""

import argparse
import asyncio
import random
import re
import sys
import tempfile
import time
from pathlib import Path

import httpx

from hypereyes.redis_client import RedisClient
from hypereyes_api.runs import FINAL_STATUSES
from hypereyes_harness.faults import SEARCH_CAP
from hypereyes_orchestrator.store import RunStore
from hypereyes_policy_sim import requestlog
from tests.chaos.checker import Report, check, read_runs, run_ids
from tests.chaos.driver import Driver, plan_asks
from tests.chaos.faults import CI, FULL, Injector, Plan, schedule
from tests.chaos.stack import ChaosStack, chaos_stack

SETTLE_S = 90.0
"""After the last client: how long the runs still going may take to end."""
COUNTERS = (
    "hypereyes_worker_fenced_writes_total",
    "hypereyes_runs_reclaimed_total",
    "hypereyes_runs_refunded_total",
    "hypereyes_runs_alone_total",
)


def parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m tests.chaos", description=__doc__)
    parser.add_argument("--seeds", default="1,2,3", help="comma-separated (default 1,2,3)")
    parser.add_argument("--ci", action="store_true", help="the short version: 36 runs, 7 faults")
    parser.add_argument("--runs", type=int, help="asks per seed (default: 120; --ci: 36)")
    parser.add_argument(
        "--cluster",
        action="store_true",
        help="on a 3-primary Redis Cluster (redis.kill then kills the queue's node)",
    )
    return parser.parse_args(argv)


async def campaign(seed: int, plan: Plan, *, cluster: bool) -> Report:
    rng = random.Random(seed)
    faults = schedule(plan, rng)
    folder = Path(tempfile.mkdtemp(prefix=f"hx-chaos-{seed}-"))
    asks = plan_asks(rng, plan.runs, plan.window_s, folder / "images")
    kinds = {k: sum(a.kind == k for a in asks) for k in ("sync", "sse", "chat")}
    on = "a 3-primary Redis Cluster" if cluster else "one Redis"
    print(f"\n## seed {seed}: {len(asks)} asks over {plan.window_s:g} s ({kinds}), on {on}")
    print(f"{len(faults)} faults, by the schedule:")
    for fault in faults:
        print(f"  {fault}")
    async with chaos_stack(folder, seed, cluster=cluster) as stack:
        print("stack up; asking", flush=True)
        started = time.monotonic()
        driver = Driver(stack.gateway_urls, started)
        injector = Injector(stack, lambda line: print(f"  fault at {line}", flush=True), started)
        try:
            clients, _ = await asyncio.gather(
                driver.run(asks, deadline_s=plan.window_s + 240), injector.play(faults)
            )
            print(f"clients done after {time.monotonic() - started:.0f} s", flush=True)
            redis = stack.redis_client()
            try:
                await _settle(redis)
                runs = await read_runs(redis)
            finally:
                await redis.aclose()
            stats = await stack.serpapi_stats()
            counters = await _worker_counters(stack)
        finally:
            await driver.aclose()
            injector.stop()
    report = check(
        clients, runs, requestlog.read(stack.request_log), int(str(stats["peak_inflight"]))
    )
    print(report.table())
    print("slowest runs:")
    for _, line in sorted(report.slowest, reverse=True)[:3]:
        print(f"  {line}")
    print("  live workers' counters: " + ", ".join(f"{k} {v:g}" for k, v in counters.items()))
    for problem in report.problems[:40]:
        print(f"  - {problem}")
    if report.cap_peak > SEARCH_CAP:
        print("  the searches in flight at the peak, by the fake SerpAPI:")
        at_peak = stats["at_peak"]
        for flight in at_peak if isinstance(at_peak, list) else []:
            print(f"    {flight}")
        for line in _said(stack.logs, CAP_CLUES):
            print(f"    {line}")
    print(f"  every process's log: {folder / 'logs'}")
    print(f"seed {seed}: {'all goals met' if report.goals_met else 'GOALS MISSED'}", flush=True)
    return report


CAP_CLUES = ("gone from Redis: put back", "AOF fsync is taking too long")
"""What the adapters and Redis log when Redis lost a lease (a clue to a search past the cap)."""


def _said(logs: Path, clues: tuple[str, ...]) -> list[str]:
    """The lines of every log in `logs` with one of `clues`, each with its file's name."""
    return [
        f"{path.name}: {line.strip()}"
        for path in sorted(logs.iterdir())
        for line in path.read_text(errors="replace").splitlines()
        if any(clue in line for clue in clues)
    ]


async def _settle(redis: RedisClient) -> None:
    """Wait (with a deadline) until every run in the store has ended."""
    store, deadline = RunStore(redis), time.monotonic() + SETTLE_S
    while time.monotonic() < deadline:
        statuses = [await store.status(run_id) for run_id in await run_ids(redis)]
        if all(status in FINAL_STATUSES for status in statuses):
            return
        await asyncio.sleep(0.5)


async def _worker_counters(stack: ChaosStack) -> dict[str, float]:
    totals = dict.fromkeys(COUNTERS, 0.0)
    async with httpx.AsyncClient(timeout=5) as client:
        for slot in stack.workers:
            if slot.process is None or not slot.process.alive():
                continue
            text = (await client.get(f"http://127.0.0.1:{slot.port}/metrics")).text
            for name in COUNTERS:
                for match in re.finditer(rf"^{name}(?:{{[^}}]*}})? (\S+)$", text, re.M):
                    totals[name] += float(match.group(1))
    return totals


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    plan = CI if args.ci else FULL
    if args.runs:
        plan = Plan(args.runs, plan.window_s, plan.faults)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    results = {seed: asyncio.run(campaign(seed, plan, cluster=args.cluster)) for seed in seeds}
    print("\n## summary")
    for seed, report in results.items():
        verdict = "all goals met" if report.goals_met else "GOALS MISSED"
        print(
            f"seed {seed}: {report.runs} runs, {report.statuses['completed']} completed: {verdict}"
        )
    return 0 if all(r.goals_met for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
