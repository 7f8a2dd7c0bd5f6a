"""Benchmark of the search adapter: cache-hit throughput, and upstream throughput under the cap.

    make bench
    PYTHONPATH=. .venv/bin/python tool-adapters/search/bench/bench_search.py --help

Everything runs on this machine as real processes: a Redis server, the fake SerpAPI of
`tests/fakes/serpapi.py` with a fixed latency L, one search adapter (pinned to CPU 0 when
the machine has two or more, so "one core" means one core) and an asyncio load
generator in this process. Figures are printed, not asserted.

1. Cache hits: every query is cached first; then concurrent clients send batches of B
   cached queries. Reported: lookups (entries) per second, request p50/p99.
2. Upstream: unique queries (all misses) with the cap at 64 against latency L. Reported:
   the fake's steady-state request rate (sampled in the middle of the run, leaving out
   ramp-up and drain) against the ceiling 64/L, and the adapter's CPU use.
"""

import argparse
import asyncio
import math
import os
import statistics
import time

import aiohttp
import httpx

from hypereyes_harness.procs import SERVICE_AUTH, start_fake_serpapi, start_search_adapter
from hypereyes_harness.supervisor import Process, cpu_seconds, redis_server
from hypereyes_search.api import SearchRequest
from hypereyes_search.client import SearchClient, text

CAP = 64


def pin(proc: Process, cpu: int) -> None:
    if (os.cpu_count() or 1) >= 2:
        os.sched_setaffinity(proc.popen.pid, {cpu})


async def cache_hits(url: str, pid: int, batch: int, clients: int, seconds: float) -> None:
    queries = [f"cached query {i}" for i in range(512)]
    async with SearchClient(url) as client:
        for i in range(0, len(queries), 32):
            await client.search([text(q) for q in queries[i : i + 32]])
    # The load generator is aiohttp with bodies made beforehand, so that it is not what
    # limits the figures (httpx's pool costs milliseconds per request at this rate).
    bodies = [
        SearchRequest(
            entries=[text(queries[(i + k) % 512]) for k in range(batch)]
        ).model_dump_json()
        for i in range(0, 512, batch)
    ]
    timings: list[float] = []
    deadline = time.perf_counter() + seconds
    headers = {"content-type": "application/json", **SERVICE_AUTH}

    async def worker(http: aiohttp.ClientSession, offset: int) -> None:
        i = offset
        while time.perf_counter() < deadline:
            started = time.perf_counter()
            async with http.post(
                f"{url}/v1/search", data=bodies[i % len(bodies)], headers=headers
            ) as response:
                body = await response.read()
            timings.append(time.perf_counter() - started)
            assert b'"cached":false' not in body, "a cache miss in the cache-hit benchmark"
            i += clients

    async with aiohttp.ClientSession() as http:
        cpu0, wall0 = cpu_seconds(pid), time.perf_counter()
        await asyncio.gather(*(worker(http, c) for c in range(clients)))
        wall, cpu = time.perf_counter() - wall0, cpu_seconds(pid) - cpu0
    timings.sort()
    lookups = len(timings) * batch / wall
    p50 = statistics.median(timings) * 1000
    p99 = timings[int(len(timings) * 0.99) - 1] * 1000
    print(
        f"  batch {batch:>2}, {clients:>2} clients: {lookups:6.0f} lookups/s "
        f"({len(timings) / wall:5.0f} requests/s), p50 {p50:5.1f} ms, p99 {p99:5.1f} ms, "
        f"adapter CPU {cpu / wall:4.0%}"
    )


async def upstream(url: str, fake: str, pid: int, latency_ms: float, seconds: float) -> None:
    ceiling = CAP / (latency_ms / 1000)
    entries = max(1000, min(4000, int(ceiling * seconds)) // 25 * 25)
    httpx.post(f"{fake}/_control/reset").raise_for_status()
    httpx.post(f"{fake}/_control/config", json={"latency_ms": latency_ms}).raise_for_status()
    tag = f"L{latency_ms:g}-{time.time_ns()}"
    batches = [[text(f"{tag} q{b}-{i}") for i in range(25)] for b in range(entries // 25)]
    samples: list[tuple[float, int]] = []

    async def sample() -> None:
        async with httpx.AsyncClient() as http:
            while True:
                stats = (await http.get(f"{fake}/_control/stats")).json()
                samples.append((time.perf_counter(), stats["requests"]))
                await asyncio.sleep(0.05)

    async with SearchClient(url) as client:
        sampler = asyncio.create_task(sample())
        cpu0, wall0 = cpu_seconds(pid), time.perf_counter()
        responses = await asyncio.gather(*(client.search(b) for b in batches))
        wall, cpu = time.perf_counter() - wall0, cpu_seconds(pid) - cpu0
        sampler.cancel()
    errors = sum(r.error is not None for resp in responses for r in resp.results)
    # Steady state: from when the fake has seen 20% of the requests to when it has seen
    # 80%, both rounded to whole waves of 64 (at long L requests start in waves).
    low, high = math.ceil(entries * 0.2 / CAP) * CAP, math.floor(entries * 0.8 / CAP) * CAP
    t_low = next(t for t, n in samples if n >= low)
    t_high = next(t for t, n in samples if n >= high)
    steady = (high - low) / (t_high - t_low)
    peak = httpx.get(f"{fake}/_control/stats").json()["peak_inflight"]
    print(
        f"  L = {latency_ms:>5g} ms, {entries} entries: "
        f"steady {steady:6.1f} req/s of 64/L = {ceiling:6.1f} "
        f"({steady / ceiling:4.0%}); whole run {entries / wall:6.1f}/s; peak in flight {peak}; "
        f"adapter CPU {cpu / wall:4.0%}; errors {errors}"
    )


async def run(args: argparse.Namespace) -> None:
    with redis_server() as redis_url:
        fake_proc, fake = start_fake_serpapi()
        adapter, url = start_search_adapter(
            {
                "REDIS_URL": redis_url,
                "SEARCH_BACKEND": "serpapi",
                "SERPAPI_API_KEY": "test-key",
                "SERPAPI_BASE_URL": fake,
                "SEARCH_URL_SIGNING_KEY": "bench-signing-key",
                "LOG_LEVEL": "warning",
            }
        )
        pin(adapter, 0)
        if (os.cpu_count() or 1) >= 2:
            os.sched_setaffinity(0, {1})  # the load generator, off the adapter's core
        try:
            print(f"cache hits ({args.seconds:g} s each; adapter on one core):")
            for batch, clients in ((1, 32), (8, 16), (32, 8)):
                await cache_hits(url, adapter.popen.pid, batch, clients, args.seconds)
            print(
                f"upstream, cap {CAP}, unique queries in batches of 25 "
                f"(~{args.upstream_seconds:g} s each):"
            )
            for latency in args.latency_ms:
                await upstream(url, fake, adapter.popen.pid, latency, args.upstream_seconds)
        finally:
            adapter.stop()
            fake_proc.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="per cache-hit run")
    parser.add_argument("--upstream-seconds", type=float, default=15.0, help="per upstream run")
    parser.add_argument(
        "--latency-ms",
        type=float,
        nargs="+",
        default=[1000, 500, 250, 100],
        help="fake upstream latencies L",
    )
    asyncio.run(run(parser.parse_args()))


if __name__ == "__main__":
    main()
