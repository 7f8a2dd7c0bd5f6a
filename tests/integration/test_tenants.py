"""One API key against the others, on the whole stack as real processes: a key's budgets
(runs at once, bytes stored) are exact under parallel requests, and what one key does
leaves the others' budgets whole. The policy is slow (30 s to a first token) and the
worker runs one run at a time, so every run admitted stays queued or running: it holds
its slot and its bytes for the whole test."""

import asyncio
import io
import time
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
from PIL import Image
from redis import Redis

from hypereyes.stored import BYTES_KEY, TOTAL
from hypereyes_gateway.auth import digest
from hypereyes_gateway.limits import RUNS_KEY
from tests.stack import Stack, stack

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


def noise_png(side: int, seed: int) -> bytes:
    """An image that doesn't compress: a PNG of about 3 bytes a pixel."""
    pixels = np.random.default_rng(seed).integers(0, 256, (side, side, 3), dtype=np.uint8)
    out = io.BytesIO()
    Image.fromarray(pixels).save(out, format="PNG", compress_level=1)
    return out.getvalue()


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
        assert redis.zcard(RUNS_KEY.format(key_id(hx, 0))) == MAX_RUNS


async def test_a_keys_bytes_stored_are_bounded_and_refused_with_when_they_free(
    hx: Stack,
) -> None:
    """15 MB a key: a run with two 5.9 MB images fits; a second is a 429 that says what is
    full and when it frees; a request larger than the whole budget is a 413; nothing a
    refusal counted is left behind, and another key stores as much."""
    images = [noise_png(1400, seed) for seed in range(3)]
    files = [("image", (f"noise-{n}.png", data, "image/png")) for n, data in enumerate(images)]
    form = {"question": "What is in these pictures?"}
    async with httpx.AsyncClient(base_url=hx.gateway, timeout=120) as http:

        async def ask(key: int, count: int) -> httpx.Response:
            return await http.post(
                "/v1/ask",
                data={**form, "options": '{"stream": true}'},
                files=files[:count],
                headers=hx.headers(key),
            )

        async with http.stream(
            "POST",
            "/v1/ask",
            data={**form, "options": '{"stream": true}'},
            files=files[:2],
            headers=hx.headers(1),
        ) as first:
            assert first.status_code == 200
            full = await ask(1, 2)
            assert full.status_code == 429, full.text
            message = full.json()["error"]["message"]
            assert "this key stores 11.8 MB of its limit of 15 MB" in message, message
            assert "expires in 24 h" in message, message
            assert 86_400 < int(full.headers["retry-after"]) <= 86_400 + 900  # + deadline
            whole = await ask(1, 3)
            assert whole.status_code == 413, whole.text
            assert "more than this key may store in all (15 MB" in whole.json()["error"]["message"]
            with Redis.from_url(hx.redis_url) as redis:
                held = redis.hget(BYTES_KEY.format(key_id(hx, 1)), TOTAL)
                assert held is not None and 11_700_000 < int(held) < 12_000_000
                # The refusals freed the slots they took.
                assert redis.zcard(RUNS_KEY.format(key_id(hx, 1))) == 1
            # Another key's budget is its own.
            async with http.stream(
                "POST",
                "/v1/ask",
                data={**form, "options": '{"stream": true}'},
                files=files[:2],
                headers=hx.headers(2),
            ) as other:
                assert other.status_code == 200


def key_id(hx: Stack, key: int) -> str:
    return digest(hx.keys[key])[:16]


HOSTILE = {
    # 17 MB: 540,000 input items (23 s of parsing on one gateway process before).
    "/v1/responses": b'{"model": "hypereyes", "input": ['
    + b",".join([b'{"role": "user", "content": "x"}'] * 540_000)
    + b"]}",
    "/v1/chat/completions": b'{"model": "hypereyes", "messages": ['
    + b",".join([b'{"role": "user", "content": "x"}'] * 540_000)
    + b"]}",
    # 1.5 M empty image objects (6.9 s before).
    "/v1/ask": b'{"question": "q", "images": [' + b",".join([b"{}"] * 1_500_000) + b"]}",
}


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
