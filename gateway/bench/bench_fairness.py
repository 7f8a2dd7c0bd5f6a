"""The fairness measurement of issue 32: the normal key's asks alone, then while another
key abuses the gateway in every way at once (`loadtests/fairness.py`: parallel submits past
its run limit, big uploads past its bytes stored, bodies of many small values, half-open
connections, crop floods); its p95 beside the abuse against alone, in one run.

    PYTHONPATH=. .venv/bin/python gateway/bench/bench_fairness.py \
        [--asks 20] [--abuser-nice 19]

Real processes (`hypereyes_harness.stack`), policy-sim with 100 ms to a first token; the abusive
client in a process of its own, at the lowest CPU priority unless told otherwise (as if on
a machine of its own). Printed, not asserted.
"""

import argparse
import asyncio

from loadtests.fairness import ABUSER_NICE, fairness_stack, p95, scenario


def run(asks: int, abuser_nice: int) -> None:
    with fairness_stack() as hx:
        alone, beside, abuse = asyncio.run(scenario(hx, asks, abuser_nice))
    print(
        f"normal key, {asks} asks each: p95 alone {p95(alone):.2f} s, beside the abuse "
        f"{p95(beside):.2f} s: ×{p95(beside) / p95(alone):.2f}"
    )
    print(
        f"abusive key (nice {abuser_nice}): {sum(abuse.statuses.values())} answers, "
        f"{abuse.per_s():.0f}/s "
        f"{dict(sorted(abuse.statuses.items()))}, "
        f"{abuse.without_retry_after} refusals without Retry-After, no answer {dict(abuse.errors)}"
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--asks", type=int, default=20, help="the normal key's, each phase")
    parser.add_argument(
        "--abuser-nice",
        type=int,
        default=ABUSER_NICE,
        help="the abusive client's CPU priority (0: the same as the services')",
    )
    args = parser.parse_args()
    run(args.asks, args.abuser_nice)
