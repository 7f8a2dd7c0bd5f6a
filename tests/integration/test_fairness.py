"""The fairness test of issue 32: one key abuses the gateway in every way at once
(`loadtests/fairness.py`) while another asks normally. The normal key's asks all complete;
the abusive key gets 4xx, with `Retry-After` where waiting helps, never a 5xx and never a
dropped connection; Redis holds no more of it than its budget. The normal key's latency
beside the abuse against alone is printed here and measured by
`gateway/bench/bench_fairness.py` (no timing is asserted: these machines are noisy)."""

from collections.abc import Iterator

import pytest
import redis

from hypereyes.stored import BYTES_KEY, TOTAL
from hypereyes_harness.stack import Stack
from loadtests.fairness import ABUSIVE, STORED_MB, fairness_stack, p95, scenario

MB = 1_000_000


@pytest.fixture(scope="module")
def hx() -> Iterator[Stack]:
    with fairness_stack() as running:
        yield running


async def test_an_abusive_key_gets_4xx_and_the_normal_key_its_answers(hx: Stack) -> None:
    alone, beside, abuse = await scenario(hx, asks=5)
    print(
        f"normal key p95: alone {p95(alone):.2f} s, beside the abuse {p95(beside):.2f} s "
        f"(×{p95(beside) / p95(alone):.2f}); the abusive key got {dict(abuse.statuses)}"
    )
    assert len(beside) == 5  # every normal ask completed (normal_asks checks each)
    assert not abuse.errors, abuse.errors
    assert abuse.statuses[429] > 0 and abuse.statuses[413] > 0, abuse.statuses
    assert not [status for status in abuse.statuses if status >= 500], abuse.statuses
    assert abuse.without_retry_after == 0
    with redis.Redis.from_url(hx.redis_url) as client:
        held = int(client.hget(BYTES_KEY.format(hx.key_id(ABUSIVE)), TOTAL) or 0)
        assert 0 < held <= STORED_MB * MB
