"""Many background Responses streams opened at once on one gateway: how many are taken,
how the rest are refused, how long until every taken one has ended.

    PYTHONPATH=. .venv/bin/python gateway/bench/bench_responses.py 300 1000

For each count N: a new stack (`hypereyes_harness.stack`: Redis, the search adapter on the demo
corpus, policy-sim with 1 s per turn, one worker with room for every run, one gateway with
no per-key limit in the way), then N clients at once, each `POST /v1/responses` with
`background` and `stream`, read to its last event. Printed, not asserted: the status codes,
the last events, the refusals' messages and `Retry-After`, the wall time.
"""

import argparse
import asyncio
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import httpx

from hypereyes_harness.stack import Stack, stack


@dataclass
class Tally:
    codes: Counter[int] = field(default_factory=Counter)
    last_events: Counter[str] = field(default_factory=Counter)
    refusals: Counter[str] = field(default_factory=Counter)
    errors: Counter[str] = field(default_factory=Counter)


async def one(client: httpx.AsyncClient, key: str, number: int, tally: Tally) -> None:
    question = f"Who commanded STS-93? ({number})"
    body: dict[str, Any] = {"model": "hypereyes", "input": question}
    body |= {"background": True, "stream": True}
    headers = {"Authorization": f"Bearer {key}"}
    last = "none"
    try:
        async with client.stream("POST", "/v1/responses", json=body, headers=headers) as r:
            tally.codes[r.status_code] += 1
            if r.status_code != 200:
                message = (await r.aread()).decode()[:80]
                tally.refusals[f"{message}… (Retry-After {r.headers.get('retry-after')})"] += 1
                return
            async for line in r.aiter_lines():
                if line.startswith("event: "):
                    last = line.removeprefix("event: ")
    except httpx.HTTPError as exc:
        tally.errors[type(exc).__name__] += 1
    tally.last_events[last] += 1


async def at_once(hx: Stack, count: int) -> None:
    tally = Tally()
    limits = httpx.Limits(max_connections=count + 10)
    async with httpx.AsyncClient(base_url=hx.gateway, timeout=300, limits=limits) as client:
        began = time.monotonic()
        await asyncio.gather(*(one(client, hx.keys[n % 3], n, tally) for n in range(count)))
        took = time.monotonic() - began
    print(f"{count} at once: {took:.1f} s; codes {dict(tally.codes)}")
    print(f"  last events {dict(tally.last_events)}; client errors {dict(tally.errors)}")
    for refusal, times in tally.refusals.items():
        print(f"  refused {times}×: {refusal}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("counts", type=int, nargs="*", default=[300, 1000])
    for count in parser.parse_args().counts:
        with stack(
            sim_env={"SIM_TTFT_MS": "1000"},
            worker_env={"ORCH_CONCURRENCY": str(min(1024, count))},
            GATEWAY_MAX_CONCURRENT_RUNS=count,
            GATEWAY_RATE_LIMIT_RPM=100_000,
            GATEWAY_MAX_BACKLOG=10 * count,
        ) as hx:
            asyncio.run(at_once(hx, count))


if __name__ == "__main__":
    main()
