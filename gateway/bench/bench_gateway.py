"""Benchmark of the gateway path: requests per second, latency, the gateway's own cost.

    make bench
    PYTHONPATH=. .venv/bin/python gateway/bench/bench_gateway.py --help

Everything runs on this machine as real processes (`hypereyes_harness.stack`): a Redis server,
the search adapter on the demo corpus, policy-sim with no simulated latency, one worker
and one gateway; the load generator is httpx in this process, closed-loop, N requests in
flight. Zero latency upstream means the figures are the system's own cost. Two requests:

- *text*: a question without an image (the heuristic policy: one text search, then the
  answer);
- *mosaic*: `POST /v1/ask` with the two-people demo mosaic (base64), answered by the
  heuristic policy in 3 turns and 2 tool rounds (2 regions, then 2 queries).

Reported: requests/s, p50/p99 end to end, and the gateway's own time per request —
end to end minus the run's `latency_ms.total` (which is the queue wait plus the run, as
the worker measures it): HTTP, authentication, limits, decoding, storing and queueing,
and hearing that the run finished. Figures are printed, not asserted.
"""

import argparse
import asyncio
import base64
import sys
import time

import httpx

from demo.mosaics import HERE, MOSAICS
from hypereyes_harness.stack import stack

TEXT_QUESTION = "What is the Hubble Space Telescope?"


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


async def level(
    url: str, headers: dict[str, str], body: dict[str, object], clients: int, n: int
) -> str:
    e2e: list[float] = []
    own: list[float] = []
    remaining = n

    async def loop(http: httpx.AsyncClient) -> None:
        nonlocal remaining
        while remaining > 0:
            remaining -= 1
            began = time.perf_counter()
            response = await http.post("/v1/ask", json=body)
            elapsed = (time.perf_counter() - began) * 1000
            answer = response.json()
            if answer.get("status") != "completed":
                raise RuntimeError(f"{response.status_code}: {response.text[:200]}")
            e2e.append(elapsed)
            own.append(elapsed - answer["latency_ms"]["total"])

    limits = httpx.Limits(max_connections=clients)
    async with httpx.AsyncClient(base_url=url, headers=headers, timeout=120, limits=limits) as http:
        began = time.perf_counter()
        await asyncio.gather(*(loop(http) for _ in range(clients)))
        seconds = time.perf_counter() - began
    return (
        f"{clients:>3} in flight | {n / seconds:6.1f} requests/s | e2e p50 {pct(e2e, 0.5):6.1f}"
        f" p99 {pct(e2e, 0.99):6.1f} ms | gateway's own p50 {pct(own, 0.5):5.1f}"
        f" p99 {pct(own, 0.99):5.1f} ms"
    )


async def run(args: argparse.Namespace, url: str, headers: dict[str, str]) -> None:
    image = base64.b64encode((HERE / MOSAICS[0].file).read_bytes()).decode()
    bodies: dict[str, dict[str, object]] = {
        "text": {"question": TEXT_QUESTION},
        "mosaic": {"question": MOSAICS[0].question, "images": [{"data": image}]},
    }
    for name, body in bodies.items():
        await level(url, headers, body, 1, 5)  # warm-up
        print(f"{name}:")
        for clients in args.clients:
            print("  " + await level(url, headers, body, clients, clients * args.per_client))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument("--per-client", type=int, default=20, help="requests per client")
    args = parser.parse_args()
    sys.stdout.reconfigure(line_buffering=True)  # type: ignore[union-attr]
    with stack(
        worker_env={"ORCH_CONCURRENCY": "64"},
        GATEWAY_RATE_LIMIT_RPM=1_000_000,
        GATEWAY_MAX_CONCURRENT_RUNS=1000,
    ) as hx:
        asyncio.run(run(args, hx.gateway, hx.headers()))


if __name__ == "__main__":
    main()
