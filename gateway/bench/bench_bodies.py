"""What hostile JSON bodies cost the process they arrive at: `/healthz`'s latency on one
gateway process alone, then while bodies of many small values arrive (the review's three:
540,000 input items, 540,000 messages, 1.5 M empty images; each refused with a 413 before
it is parsed, docs/security.md#bodies-that-take-long-to-parse).

    PYTHONPATH=. .venv/bin/python gateway/bench/bench_bodies.py [--rounds 5]

Everything runs here as real processes (`hypereyes_harness.stack`); the probe is one httpx client,
one request every 20 ms. Printed, not asserted: p50, p99 and the worst probe, alone and
under the attack, and their ratio in this run.
"""

import argparse
import asyncio
import time

import httpx

from hypereyes_harness.stack import KEYS, stack
from loadtests.fairness import HOSTILE


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


async def probe(url: str, until: asyncio.Event, at_least: int) -> list[float]:
    took: list[float] = []
    async with httpx.AsyncClient(base_url=url, timeout=60) as http:
        while not until.is_set() or len(took) < at_least:
            began = time.perf_counter()
            (await http.get("/healthz")).raise_for_status()
            took.append((time.perf_counter() - began) * 1000)
            await asyncio.sleep(0.02)
    return took


async def attack(url: str, rounds: int) -> list[int]:
    headers = {"Authorization": f"Bearer {KEYS[1]}", "Content-Type": "application/json"}
    statuses = []
    async with httpx.AsyncClient(base_url=url, timeout=120, headers=headers) as http:
        for _ in range(rounds):
            replies = await asyncio.gather(
                *(http.post(path, content=body) for path, body in HOSTILE.items())
            )
            statuses += [reply.status_code for reply in replies]
    return statuses


def line(name: str, took: list[float]) -> str:
    return (
        f"{name:>14}: {len(took):4} probes  p50 {pct(took, 0.5):6.1f} ms  "
        f"p99 {pct(took, 0.99):6.1f} ms  max {max(took):7.1f} ms"
    )


async def main(url: str, rounds: int) -> None:
    quiet = asyncio.Event()
    quiet.set()
    alone = await probe(url, quiet, at_least=200)
    under = asyncio.Event()
    probing = asyncio.create_task(probe(url, under, at_least=50))
    statuses = await attack(url, rounds)
    under.set()
    attacked = await probing
    print(line("alone", alone))
    print(line("under attack", attacked))
    print(f"{'ratio':>14}: p99 ×{pct(attacked, 0.99) / pct(alone, 0.99):.2f}")
    print(
        f"{'attack':>14}: {len(statuses)} bodies ({sum(map(len, HOSTILE.values())) / 1e6:.0f} MB "
        f"a round), statuses {sorted(set(statuses))}"
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5, help="rounds of the three bodies")
    args = parser.parse_args()
    with stack() as hx:
        asyncio.run(main(hx.gateway, args.rounds))
