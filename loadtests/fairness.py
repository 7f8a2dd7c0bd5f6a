"""Two keys on one stack: one asks normally, the other abuses the gateway in every way the
review found at once — parallel submits past its run limit, big uploads past its bytes
stored, bodies of many small values, half-open connections, floods of crop reads. For
`tests/integration/test_fairness.py` (what must hold) and `gateway/bench/bench_fairness.py`
(the normal key's latency, alone and beside the abuse, in one run)."""

import asyncio
import base64
import contextlib
import io
import multiprocessing
import os
import queue
import socket
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from multiprocessing.context import SpawnProcess
from multiprocessing.queues import Queue
from multiprocessing.synchronize import Event

import httpx
import numpy as np
from PIL import Image

from demo.mosaics import HERE, MOSAICS
from hypereyes_harness.stack import Stack, stack

NORMAL, ABUSIVE = 1, 0
"""The keys of `hypereyes_harness.stack` each plays."""
STORED_MB = 40
"""The abusive key's budget of bytes stored in the scenario."""
HALF_OPEN = 200
ITEM = b'{"role": "user", "content": "x"}'
HOSTILE = {
    # 17 MB: 540,000 input items (23 s of parsing on one gateway process before).
    "/v1/responses": b'{"model": "hypereyes", "input": [' + b",".join([ITEM] * 540_000) + b"]}",
    "/v1/chat/completions": b'{"model": "hypereyes", "messages": ['
    + b",".join([ITEM] * 540_000)
    + b"]}",
    # 1.5 M empty image objects (6.9 s before).
    "/v1/ask": b'{"question": "q", "images": [' + b",".join([b"{}"] * 1_500_000) + b"]}",
}
"""The review's bodies of many small values, by the path each was sent to."""


@contextlib.contextmanager
def fairness_stack() -> Iterator[Stack]:
    """The stack of the scenario: a policy quick enough that runs end, a key's rate high
    so that its other budgets are what is tried, half-open connections closed in 2 s."""
    with stack(
        sim_env={"SIM_TTFT_MS": "100"},
        common_env={"HTTP_HEADER_TIMEOUT_S": "2"},
        GATEWAY_MAX_CONCURRENT_RUNS=4,
        GATEWAY_RATE_LIMIT_RPM=100_000,
        GATEWAY_MAX_KEY_STORED_MB=STORED_MB,
    ) as running:
        yield running


@dataclass
class Abuse:
    statuses: Counter[int] = field(default_factory=Counter)
    without_retry_after: int = 0
    """429s and 503s that did not say when to come back."""
    errors: Counter[str] = field(default_factory=Counter)
    """Requests that got no answer at all, by exception."""
    began: float = 0.0
    ended: float = 0.0
    """When the abuse began and ended (`time.monotonic()`)."""

    def per_s(self) -> float:
        """Answers a second."""
        return sum(self.statuses.values()) / max(self.ended - self.began, 1e-9)

    def saw(self, reply: httpx.Response) -> None:
        self.statuses[reply.status_code] += 1
        if reply.status_code in (429, 503) and "retry-after" not in reply.headers:
            self.without_retry_after += 1


def noise_png(side: int, seed: int) -> bytes:
    """An image that doesn't compress: a PNG of about 3 bytes a pixel."""
    pixels = np.random.default_rng(seed).integers(0, 256, (side, side, 3), dtype=np.uint8)
    out = io.BytesIO()
    Image.fromarray(pixels).save(out, format="PNG", compress_level=1)
    return out.getvalue()


def mosaic_ask() -> dict[str, object]:
    mosaic = MOSAICS[0]
    image = base64.b64encode((HERE / mosaic.file).read_bytes()).decode()
    return {"question": mosaic.question, "images": [{"data": image}]}


async def normal_asks(hx: Stack, count: int) -> list[float]:
    """The normal key's asks, one after another: each one's seconds to its answer."""
    took = []
    async with httpx.AsyncClient(base_url=hx.gateway, timeout=120) as http:
        for _ in range(count):
            began = time.perf_counter()
            reply = await http.post("/v1/ask", json=mosaic_ask(), headers=hx.headers(NORMAL))
            reply.raise_for_status()
            assert reply.json()["status"] == "completed", reply.text[:300]
            took.append(time.perf_counter() - began)
    return took


async def crops_of_a_run(hx: Stack, http: httpx.AsyncClient) -> list[str]:
    """A completed run of the abusive key's, and the paths of its crops."""
    reply = await http.post("/v1/ask", json=mosaic_ask(), headers=hx.headers(ABUSIVE))
    reply.raise_for_status()
    run = reply.json()["id"]
    count = reply.json()["images"]  # the input and the crops its turns cut
    assert count > 1, reply.text[:300]
    return [f"/v1/runs/{run}/images/img_{n}" for n in range(1, count)]


async def abuse(hx: Stack, started: Event, until: Event) -> Abuse:
    """Every abuse at once, over and over, from `started` until `until` is set (events of
    the scenario's process: neither call blocks)."""
    seen = Abuse(began=time.monotonic())
    headers = hx.headers(ABUSIVE)
    big = [("image", (f"noise-{n}.png", noise_png(1400, n), "image/png")) for n in range(2)]
    host, port = hx.gateway.removeprefix("http://").rsplit(":", 1)
    limits = httpx.Limits(max_connections=400, max_keepalive_connections=100)
    async with httpx.AsyncClient(base_url=hx.gateway, timeout=120, limits=limits) as http:
        crops = await crops_of_a_run(hx, http)

        async def forever(send: object) -> None:
            while not until.is_set():
                try:
                    replies = await send()  # type: ignore[operator]
                except httpx.HTTPError as exc:
                    seen.errors[type(exc).__name__] += 1
                    continue
                for reply in replies:
                    seen.saw(reply)

        async def submits() -> list[httpx.Response]:
            body = {"model": "hypereyes", "input": "What is this?", "background": True}
            return list(
                await asyncio.gather(
                    *(http.post("/v1/responses", json=body, headers=headers) for _ in range(20))
                )
            )

        async def uploads() -> list[httpx.Response]:
            form = {"question": "What is in these pictures?"}
            return [await http.post("/v1/ask", data=form, files=big, headers=headers, timeout=5)]

        async def bodies() -> list[httpx.Response]:
            json = {**headers, "Content-Type": "application/json"}
            body = HOSTILE["/v1/responses"]
            return [await http.post("/v1/responses", content=body, headers=json)]

        async def crop_flood() -> list[httpx.Response]:
            return list(
                await asyncio.gather(*(http.get(path, headers=headers) for path in crops * 20))
            )

        sockets = half_open(host, int(port))
        started.set()
        try:
            await asyncio.gather(*map(forever, (submits, uploads, bodies, crop_flood)))
        finally:
            seen.ended = time.monotonic()
            for sock in sockets:
                sock.close()
    return seen


def half_open(host: str, port: int) -> list[socket.socket]:
    """Connections that send half a request head and then nothing."""
    sockets = []
    for _ in range(HALF_OPEN):
        sock = socket.create_connection((host, port), timeout=5)
        sock.sendall(b"POST /v1/ask HTTP/1.1\r\nHost: x\r\nContent-Le")
        sockets.append(sock)
    return sockets


def p95(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(0.95 * (len(ordered) - 1)))]


ABUSER_NICE = 19
"""The abusive client's CPU priority by default: the lowest, as if it ran on a machine of
its own. On a 2-core machine its client work (most of a core) otherwise comes out of the
services' share, which says more about the machine than about the gateway."""


async def scenario(
    hx: Stack, asks: int, abuser_nice: int = ABUSER_NICE
) -> tuple[list[float], list[float], Abuse]:
    """The normal key's asks alone, then beside the abuse; what the abusive key got. The
    abuse runs in a process of its own (at `abuser_nice`): in the normal client's event loop
    its thousands of requests would delay the normal asks' own reads."""
    alone = await normal_asks(hx, asks)
    spawn = multiprocessing.get_context("spawn")
    started, until, out = spawn.Event(), spawn.Event(), spawn.Queue()
    abuser = spawn.Process(
        target=_abuser, args=(replace(hx, procs=[]), abuser_nice, started, until, out)
    )
    abuser.start()
    try:
        await asyncio.to_thread(_until_started, abuser, started, out)
        beside = await normal_asks(hx, asks)
    finally:
        until.set()
    try:
        seen = await asyncio.to_thread(_abuse_seen, out)
    finally:
        abuser.join(10)
        abuser.kill()
    return alone, beside, seen


def _abuser(hx: Stack, nice: int, started: Event, until: Event, out: "Queue[Abuse | str]") -> None:
    """The abusive client's process: the abuse from when it is set up until `until`."""
    os.nice(nice)
    try:
        out.put(asyncio.run(abuse(hx, started, until)))
    except Exception as exc:  # the parent raises it: a failed set-up is the scenario's
        out.put(f"the abusive client failed: {exc!r}")


def _until_started(abuser: SpawnProcess, started: Event, out: "Queue[Abuse | str]") -> None:
    deadline = time.monotonic() + 120
    while not started.wait(0.2):
        if not abuser.is_alive():
            _abuse_seen(out, timeout_s=5)  # raises what it said before it ended
            raise RuntimeError("the abusive client ended before it began")
        if time.monotonic() > deadline:
            raise RuntimeError("the abusive client did not begin in 120 s")


def _abuse_seen(out: "Queue[Abuse | str]", timeout_s: float = 60) -> Abuse:
    try:
        seen = out.get(timeout=timeout_s)
    except queue.Empty:
        raise RuntimeError("the abusive client ended without a word") from None
    if isinstance(seen, str):
        raise RuntimeError(seen)
    return seen
