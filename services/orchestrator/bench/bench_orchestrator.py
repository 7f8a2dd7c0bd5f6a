"""Benchmark of the orchestrator: overhead per turn under load, CPU per run, fan-out ratio.

    make bench
    PYTHONPATH=. .venv/bin/python services/orchestrator/bench/bench_orchestrator.py --help

Everything runs on this machine as real processes: a Redis server, the fake SerpAPI of
`tests/fakes/serpapi.py` with a fixed latency L, one search adapter (serpapi backend,
cap 64), policy-sim replaying scripted turns with a fixed time to first token T (no
jitter, no per-token delay) and one orchestrator worker; runs are submitted with
`hypereyes_orchestrator.client` from this process. Every run has its own synthetic
1-megapixel image and its own queries, so no search is a cache hit. Figures are printed,
not asserted.

1. Overhead per turn at 1, 16 and 64 (`--levels`) concurrent runs of a 3-round run (4 regions, then
   3 queries, then 4 more regions, then the answer: 4 turns). Two figures per run:
   - *unsimulated*: end to end (submission to result) minus what is simulated, 4·T and
     3·L, per turn. It holds everything that isn't the model or the search engine: the
     queue, our services, the HTTP hops, Redis, and waiting for the cap of 64 when more
     than 64 searches are in flight (at 64 runs a round asks for 256);
   - *engine*: the worker's own time outside policy calls and tool rounds, per turn
     (`latency_ms.overhead_ms`: decoding, checkpoints, events, the queue-free rest);
   - where the rest goes: a policy call's time over T (the HTTP hop, encoding the body,
     policy-sim's own work) and a tool round's over L (crops, the adapter, the fake's
     fetch of each image, and waiting for the cap).
2. CPU time per run: the worker process's user + system CPU over each level's runs.
3. Fan-out: the tool time of a round of 8 regions over that of a round of 1 region
   (medians). Serial crop-then-search would be 8; the target is at most 1.05.
4. CPU per ask, per process: the same 3-round image runs, and text-only asks (one round
   of 3 queries, then the answer), asked through a gateway (`POST /v1/ask`, `--cpu-at-once`
   at a time): the user + system CPU of the gateway, the worker and the adapter (from
   /proc, the processes' own counters) over the asks, divided by their number, and the
   same processes' CPU while idle (heartbeats, metrics), per second, to set it apart.
"""

import argparse
import asyncio
import base64
import json
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx
from PIL import Image, ImageDraw
from redis.asyncio import BlockingConnectionPool, Redis

from hypereyes.images import encode_jpeg
from hypereyes_api.runs import RunResult
from hypereyes_gateway.auth import digest
from hypereyes_harness.procs import (
    start_fake_serpapi,
    start_gateway,
    start_policy_sim,
    start_search_adapter,
    start_worker,
)
from hypereyes_harness.supervisor import Process, cpu_seconds, redis_server
from hypereyes_orchestrator.client import OrchestratorClient

LEFT = [[0, 0, 0.5, 0.5], [0.5, 0, 1, 0.5], [0, 0.5, 0.5, 1], [0.5, 0.5, 1, 1]]
RIGHT = [[0.1, 0.1, 0.6, 0.6], [0.4, 0.1, 0.9, 0.6], [0.1, 0.4, 0.6, 0.9], [0.4, 0.4, 0.9, 0.9]]
ANSWER = "<reason>Done.</reason><answer>a synthetic picture</answer>"
API_KEY = "hx-bench-key"


def image_search(boxes: list[list[float]]) -> str:
    call = {"name": "image_search", "arguments": {"image_id": "img_0", "area": boxes}}
    return f"<reason>Look.</reason><tool_call>{json.dumps(call)}</tool_call>"


def text_search(queries: list[str]) -> str:
    call = {"name": "text_search", "arguments": {"input": queries}}
    return f"<reason>Read.</reason><tool_call>{json.dumps(call)}</tool_call>"


def three_rounds(question: str) -> list[str]:
    queries = [f"{question} entity {k}" for k in range(3)]
    return [image_search(LEFT), text_search(queries), image_search(RIGHT), ANSWER]


def one_round(boxes: int) -> list[str]:
    step = 1 / boxes
    area = [[round(i * step, 4), 0, round((i + 1) * step, 4), 1] for i in range(boxes)]
    return [image_search(area), ANSWER]


def synthetic_image(seed: int) -> bytes:
    """A 1000×1000 picture of random rectangles: every crop differs from every other."""
    rng = random.Random(seed)
    image = Image.new("RGB", (1000, 1000), (rng.randrange(256), 128, 200))
    draw = ImageDraw.Draw(image)
    for _ in range(60):
        x, y = rng.randrange(950), rng.randrange(950)
        w, h = rng.randrange(20, 300), rng.randrange(20, 300)
        colour = (rng.randrange(256), rng.randrange(256), rng.randrange(256))
        draw.rectangle((x, y, x + w, y + h), fill=colour)
    return encode_jpeg(image, quality=90)


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def spread(name: str, values: list[float]) -> str:
    return f"{name} p50 {pct(values, 0.5):.1f} p99 {pct(values, 0.99):.1f} ms"


class Bench:
    def __init__(self, client: OrchestratorClient, ttft_s: float, latency_s: float) -> None:
        self.client = client
        self.ttft_s = ttft_s
        self.latency_s = latency_s

    async def one(self, question: str, seed: int) -> tuple[float, RunResult]:
        began = time.perf_counter()
        run_id = await self.client.submit(question, [synthetic_image(seed)])
        result = await self.client.wait(run_id)
        if result.status != "completed":
            raise RuntimeError(f"{question}: {result.status} ({result.error})")
        return time.perf_counter() - began, result

    async def level(self, concurrency: int, runs: int, offset: int) -> None:
        """`runs` runs, `concurrency` in flight at a time (closed loop)."""
        queue = list(range(offset, offset + runs))
        done: list[tuple[float, RunResult]] = []

        async def loop() -> None:
            while queue:
                n = queue.pop(0)
                done.append(await self.one(f"run {n}", n))

        await asyncio.gather(*(loop() for _ in range(concurrency)))
        simulated = 4 * self.ttft_s + 3 * self.latency_s
        unsimulated = [(e2e - simulated) / 4 * 1000 for e2e, _ in done]
        engine = [r.latency_ms.overhead_ms / 4 for _, r in done]
        policy = [r.latency_ms.policy_ms / 4 - self.ttft_s * 1000 for _, r in done]
        tools = [r.latency_ms.tools_ms / 3 - self.latency_s * 1000 for _, r in done]
        e2e = [e * 1000 for e, _ in done]
        figures = [spread("e2e", e2e), spread("unsimulated/turn", unsimulated)]
        figures.append(spread("engine/turn", engine))
        figures.append(spread("policy call − T", policy))
        figures.append(spread("tool round − L", tools))
        print(f"{concurrency:>3} at once | " + " | ".join(figures) + f" ({len(done)} runs)")

    async def fan_out(self, repeats: int, offset: int) -> None:
        rounds: dict[int, list[float]] = {1: [], 8: []}
        for i in range(repeats):
            for boxes in (1, 8):
                _, result = await self.one(f"fan-out {boxes} {i}", offset + 10 * i + boxes)
                rounds[boxes].append(result.trajectory[0].tools_ms)
        one, eight = statistics.median(rounds[1]), statistics.median(rounds[8])
        print(
            f"fan-out: a round of 1 region {one:.0f} ms, of 8 regions {eight:.0f} ms "
            f"(medians of {repeats}, L = {self.latency_s * 1000:.0f} ms): "
            f"ratio {eight / one:.3f}"
        )


def text_only(question: str) -> list[str]:
    return [text_search([f"{question} topic {k}" for k in range(3)]), ANSWER]


class Asks:
    """Asks through the gateway, and the CPU they cost each of the project's processes."""

    def __init__(self, http: httpx.AsyncClient, procs: dict[str, Process]) -> None:
        self.http = http
        self.procs = procs

    def cpu(self) -> dict[str, float]:
        return {name: cpu_seconds(proc.popen.pid) for name, proc in self.procs.items()}

    async def ask(self, kind: str, n: int) -> None:
        body: dict[str, object] = {"question": f"{kind} {n}"}
        if kind == "ask":
            image = base64.b64encode(synthetic_image(2_000_000 + n)).decode()
            body["images"] = [{"data": image}]
        response = await self.http.post("/v1/ask", json=body)
        answer = response.json()
        if response.status_code != 200 or answer.get("status") != "completed":
            raise RuntimeError(f"{kind} {n}: {response.status_code} {answer}")

    async def idle(self, seconds: float) -> dict[str, float]:
        before = self.cpu()
        await asyncio.sleep(seconds)
        return {k: (v - before[k]) / seconds * 1000 for k, v in self.cpu().items()}

    async def per_ask(self, kind: str, runs: int, at_once: int) -> dict[str, float]:
        queue = list(range(runs))

        async def loop() -> None:
            while queue:
                await self.ask(kind, queue.pop(0))

        before = self.cpu()
        await asyncio.gather(*(loop() for _ in range(at_once)))
        return {k: (v - before[k]) / runs * 1000 for k, v in self.cpu().items()}


def cpu_line(label: str, figures: dict[str, float], unit: str) -> str:
    parts = [f"{name} {ms:.1f}" for name, ms in figures.items()]
    return f"{label}: " + ", ".join(parts) + f"; all {sum(figures.values()):.1f} {unit}"


async def cpu_per_ask(
    args: argparse.Namespace, redis_url: str, adapter_url: str, procs: dict[str, Process]
) -> None:
    gateway, gateway_url = start_gateway(
        {
            "REDIS_URL": redis_url,
            "HYPEREYES_API_KEYS": digest(API_KEY),
            "GATEWAY_RATE_LIMIT_RPM": "1000000",
            "GATEWAY_MAX_CONCURRENT_RUNS": "1000",
            "LOG_LEVEL": "warning",
        }
    )
    try:
        headers = {"Authorization": f"Bearer {API_KEY}"}
        async with httpx.AsyncClient(base_url=gateway_url, headers=headers, timeout=120) as http:
            asks = Asks(http, {"gateway": gateway, **procs})
            await asks.ask("ask", args.cpu_runs - 1)  # warm-up: its first image and imports
            await asks.ask("text", args.cpu_runs - 1)
            idle = await asks.idle(5)
            print(cpu_line("idle, CPU per second", idle, "ms/s"))
            for kind, what in (("ask", "3-round image ask"), ("text", "text-only ask")):
                spent = await asks.per_ask(kind, args.cpu_runs - 1, args.cpu_at_once)
                print(cpu_line(f"CPU per {what} ({args.cpu_at_once} at once)", spent, "ms"))
    finally:
        gateway.stop()


def script(path: Path, args: argparse.Namespace) -> None:
    lines = [{"question": f"run {n}", "turns": three_rounds(f"run {n}")} for n in range(args.runs)]
    for n in range(args.cpu_runs):
        lines.append({"question": f"ask {n}", "turns": three_rounds(f"ask {n}")})
        lines.append({"question": f"text {n}", "turns": text_only(f"text {n}")})
    for i in range(args.fan_out_repeats):
        for boxes in (1, 8):
            lines.append({"question": f"fan-out {boxes} {i}", "turns": one_round(boxes)})
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))


async def run(args: argparse.Namespace) -> None:
    levels = [(1, args.sequential_runs)] + [(n, n * args.waves) for n in args.levels]
    args.runs = args.warmup + sum(n for _, n in levels)
    procs: list[Process] = []
    with redis_server() as redis_url, tempfile.TemporaryDirectory() as tmp:
        script_path = Path(tmp) / "script.jsonl"
        script(script_path, args)
        try:
            fake, fake_url = start_fake_serpapi(latency_ms=args.latency_ms)
            adapter, adapter_url = start_search_adapter(
                {
                    "REDIS_URL": redis_url,
                    "SEARCH_BACKEND": "serpapi",
                    "SERPAPI_API_KEY": "bench",
                    "SERPAPI_BASE_URL": fake_url,
                    "SEARCH_URL_SIGNING_KEY": "bench-signing-key",
                }
            )
            sim, sim_url = start_policy_sim(
                {
                    "SIM_POLICY": "script",
                    "SIM_SCRIPT": str(script_path),
                    "SIM_TTFT_MS": str(args.ttft_ms),
                }
            )
            worker, _ = start_worker(
                {
                    "REDIS_URL": redis_url,
                    "POLICY_URL": f"{sim_url}/v1",
                    "SEARCH_URL": adapter_url,
                    "ORCH_CONCURRENCY": str(max(args.levels)),
                    "LOG_LEVEL": "warning",
                }
            )
            procs = [fake, adapter, sim, worker]
            # As the services' pools: callers wait for one of a few connections.
            redis = Redis(
                connection_pool=BlockingConnectionPool.from_url(
                    redis_url, max_connections=32, timeout=120
                )
            )
            bench = Bench(OrchestratorClient(redis), args.ttft_ms / 1000, args.latency_ms / 1000)
            print(
                f"T = {args.ttft_ms:g} ms per turn, L = {args.latency_ms:g} ms per search; "
                "a run: 4 turns, 3 rounds (4 regions, 3 queries, 4 regions), 1-MP image"
            )
            offset = 0
            await bench.level(1, args.warmup, offset)  # warm-up, reported too
            offset += args.warmup
            for concurrency, runs in levels:
                cpu = cpu_seconds(worker.popen.pid)
                await bench.level(concurrency, runs, offset)
                per_run = (cpu_seconds(worker.popen.pid) - cpu) / runs * 1000
                print(f"{concurrency:>3} at once | worker CPU per run: {per_run:.1f} ms")
                offset += runs
            await bench.fan_out(args.fan_out_repeats, 1_000_000)
            procs_by_name = {"worker": worker, "adapter": adapter}
            await cpu_per_ask(args, redis_url, adapter_url, procs_by_name)
            await redis.aclose()
        finally:
            for proc in procs:
                proc.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ttft-ms", type=float, default=100.0, help="simulated time per turn")
    parser.add_argument("--latency-ms", type=float, default=200.0, help="upstream latency L")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--sequential-runs", type=int, default=20)
    parser.add_argument(
        "--levels",
        type=lambda text: [int(n) for n in text.split(",")],
        default=[16, 64],
        help="runs in flight at once after the sequential ones, e.g. 100,500 (the worker's "
        "ORCH_CONCURRENCY is the largest)",
    )
    parser.add_argument("--waves", type=int, default=2, help="runs per level: waves × level")
    parser.add_argument("--fan-out-repeats", type=int, default=7)
    parser.add_argument("--cpu-runs", type=int, default=40, help="asks of each kind for CPU")
    parser.add_argument("--cpu-at-once", type=int, default=8, help="asks in flight for CPU")
    sys.stdout.reconfigure(line_buffering=True)  # type: ignore[union-attr]
    asyncio.run(run(parser.parse_args()))


if __name__ == "__main__":
    main()
