"""The fairness measurement of issue 32: the normal key's asks alone, then while another
key abuses the gateway in every way at once (`harness/fairness.py`: parallel submits past
its run limit, big uploads past its bytes stored, bodies of many small values, half-open
connections, crop floods); its p95 beside the abuse against alone, in one run.

    PYTHONPATH=. .venv/bin/python gateway/bench/bench_fairness.py [--asks 20]

Real processes (`harness/stack.py`), policy-sim with 100 ms to a first token. Printed, not
asserted.
"""

import argparse
import asyncio

from harness.fairness import fairness_stack, p95, scenario


def run(asks: int) -> None:
    with fairness_stack() as hx:
        alone, beside, abuse = asyncio.run(scenario(hx, asks))
    print(
        f"normal key, {asks} asks each: p95 alone {p95(alone):.2f} s, beside the abuse "
        f"{p95(beside):.2f} s: ×{p95(beside) / p95(alone):.2f}"
    )
    print(
        f"abusive key: {sum(abuse.statuses.values())} answers "
        f"{dict(sorted(abuse.statuses.items()))}, "
        f"{abuse.without_retry_after} refusals without Retry-After, no answer {dict(abuse.errors)}"
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--asks", type=int, default=20, help="the normal key's, each phase")
    run(parser.parse_args().asks)
