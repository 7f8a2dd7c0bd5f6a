"""One API key against the others, on the whole stack as real processes: a key's budgets
(runs at once, bytes stored) are exact under parallel requests, and what one key does
leaves the others' budgets whole. The policy is slow (30 s to a first token) and the
worker runs one run at a time, so every run admitted stays queued or running: it holds
its slot and its bytes for the whole test."""

import asyncio
import time
from collections.abc import Iterator
from contextlib import AbstractAsyncContextManager

import httpx
import pytest
from redis import Redis

from hypereyes.stored import BYTES_KEY, TOTAL
from hypereyes_gateway.limits import RUNS_KEY
from hypereyes_harness.stack import Stack, stack
from loadtests.fairness import HOSTILE, noise_png

MAX_RUNS = 8
STORED_MB = 15


@pytest.fixture(scope="module")
def hx() -> Iterator[Stack]:
    with stack(
        sim_env={"SIM_TTFT_MS": "30000"},
        worker_env={"ORCH_CONCURRENCY": "1"},
        GATEWAY_MAX_CONCURRENT_RUNS=MAX_RUNS,
        GATEWAY_RATE_LIMIT_RPM=10_000,
        GATEWAY_MAX_KEY_STORED_MB=STORED_MB,
    ) as running:
        yield running


async def test_parallel_submits_take_exactly_the_keys_run_slots(hx: Stack) -> None:
    """Forty background responses at once from one key, each a few awaits from being
    stored when it takes its slot: exactly the key's eight are queued, the rest are 429s
    with Retry-After, and another key still gets its own."""
    body = {"model": "hypereyes", "input": "What is the tallest mountain?", "background": True}
    async with httpx.AsyncClient(base_url=hx.gateway, timeout=60) as http:
        replies = await asyncio.gather(
            *(http.post("/v1/responses", json=body, headers=hx.headers(0)) for _ in range(40))
        )
        statuses = sorted(r.status_code for r in replies)
        assert statuses == [200] * MAX_RUNS + [429] * (40 - MAX_RUNS), statuses
        assert all(int(r.headers["retry-after"]) >= 1 for r in replies if r.status_code == 429)
        refused = [r.json()["error"]["message"] for r in replies if r.status_code == 429]
        assert all("runs at once" in message for message in refused), refused[:3]
        other = await http.post("/v1/responses", json=body, headers=hx.headers(2))
        assert other.status_code == 200
    with Redis.from_url(hx.redis_url) as redis:
        assert redis.zcard(RUNS_KEY.format(hx.key_id(0))) == MAX_RUNS


async def test_a_keys_bytes_stored_are_bounded_and_refused_with_when_they_free(
    hx: Stack,
) -> None:
    """15 MB a key: a run with two 5.9 MB images fits; a second is a 429 that says what is
    full and when it frees; a request larger than the whole budget is a 413; nothing a
    refusal counted is left behind, and another key stores as much."""
    images = [noise_png(1400, seed) for seed in range(3)]
    files = [("image", (f"noise-{n}.png", data, "image/png")) for n, data in enumerate(images)]
    form = {"question": "What is in these pictures?", "options": '{"stream": true}'}
    async with httpx.AsyncClient(base_url=hx.gateway, timeout=120) as http:

        def ask(key: int, count: int) -> AbstractAsyncContextManager[httpx.Response]:
            """Streamed: a run admitted holds its slot and bytes while its stream is open."""
            return http.stream(
                "POST", "/v1/ask", data=form, files=files[:count], headers=hx.headers(key)
            )

        async def refused(key: int, count: int) -> httpx.Response:
            async with ask(key, count) as reply:
                await reply.aread()
                return reply

        async with ask(1, 2) as first:
            assert first.status_code == 200
            full = await refused(1, 2)
            assert full.status_code == 429, full.text
            message = full.json()["error"]["message"]
            assert "this key stores 11.8 MB of its limit of 15 MB" in message, message
            assert "expires in 24 h" in message, message
            assert 86_400 < int(full.headers["retry-after"]) <= 86_400 + 900  # + deadline
            whole = await refused(1, 3)
            assert whole.status_code == 413, whole.text
            assert "more than this key may store in all (15 MB" in whole.json()["error"]["message"]
            with Redis.from_url(hx.redis_url) as redis:
                held = redis.hget(BYTES_KEY.format(hx.key_id(1)), TOTAL)
                assert held is not None and 11_700_000 < int(held) < 12_000_000
                # The refusals freed the slots they took.
                assert redis.zcard(RUNS_KEY.format(hx.key_id(1))) == 1
            # Another key's budget is its own.
            async with ask(2, 2) as other:
                assert other.status_code == 200


async def test_huge_json_bodies_are_refused_unparsed_and_the_process_answers_meanwhile(
    hx: Stack,
) -> None:
    """Bodies of many small values are refused as they arrive (413 naming the bound), so
    the process they arrive at keeps answering its other clients: a probe of /healthz
    beside them never waits a second (before, each held the loop for many seconds)."""
    probes: list[float] = []
    async with httpx.AsyncClient(base_url=hx.gateway, timeout=60) as http:
        done = asyncio.Event()

        async def probe() -> None:
            async with httpx.AsyncClient(base_url=hx.gateway, timeout=60) as other:
                while not done.is_set():
                    began = time.perf_counter()
                    assert (await other.get("/healthz")).status_code == 200
                    probes.append(time.perf_counter() - began)
                    await asyncio.sleep(0.02)

        async def attack(path: str, body: bytes, key: int) -> httpx.Response:
            headers = {**hx.headers(key), "Content-Type": "application/json"}
            return await http.post(path, content=body, headers=headers)

        prober = asyncio.create_task(probe())
        try:
            replies = await asyncio.gather(
                *(attack(path, body, 1) for path, body in HOSTILE.items() for _ in range(2))
            )
        finally:
            done.set()
            await prober
    for reply in replies:
        assert reply.status_code == 413, reply.text[:300]
        assert "the JSON body has more than" in reply.text
    assert probes and max(probes) < 1.0, sorted(probes)[-5:]
