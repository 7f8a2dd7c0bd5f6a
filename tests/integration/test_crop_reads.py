"""One key's reads of its runs' crops against another's, on the whole stack as real
processes: a key's image reads are rate limited (`GATEWAY_IMAGE_READS_PER_MIN`), the
re-cuts of one gateway process are shared fairly between keys (`Recutter`), and a crop
whose client left while it waited is dropped, not cut.

Each run is of one 16-megapixel photo with 150 crops (three `image_search` calls of 50
boxes each, scripted for policy-sim); the flooding key has two. Every crop read is of a
crop not read before, so each is a real re-cut (the input decoded whole, then cut), never
the process's cache."""

import asyncio
import io
import json
import time
from collections.abc import AsyncIterator, Iterator

import httpx
import numpy as np
import pytest
from PIL import Image
from prometheus_client.parser import text_string_to_metric_families

from hypereyes_harness.stack import Stack, stack
from tests.waits import eventually

READS_PER_MIN = 100
QUESTION = "Which of these 150 boxes are worth a look?"
CALLS, BOXES = 3, 50
"""As many as a run's context holds with their results."""


def _boxes(call: int) -> list[list[float]]:
    """50 distinct boxes a call: a 10×5 grid, shifted by the call's number. Small, so that
    the run's context holds them; a crop's cost is its input's decode anyway."""
    at = call * 0.01
    return [
        [x * 0.09 + at, y * 0.18 + at, x * 0.09 + at + 0.03, y * 0.18 + at + 0.03]
        for x in range(10)
        for y in range(5)
    ]


def _turns() -> list[str]:
    turns = []
    for call in range(CALLS):
        arguments = {"image_id": "img_0", "area": _boxes(call)}
        tool_call = json.dumps({"name": "image_search", "arguments": arguments})
        turns.append(f"<reason>Look at every box.</reason><tool_call>{tool_call}</tool_call>")
    return [*turns, "<reason>Done.</reason><answer>None of them.</answer>"]


def photo(seed: int) -> bytes:
    """A 4,000 × 4,000 JPEG (6 MB) of a noisy gradient: each crop of it cut again decodes
    16 M pixels, about 0.2 s of a core."""
    side = 4000
    y, x = np.mgrid[0:side, 0:side]
    rgb = np.stack([x * 255 // side, y * 255 // side, (x + y) * 127 // side], -1)
    noise = np.random.default_rng(seed).integers(0, 40, rgb.shape)
    out = io.BytesIO()
    Image.fromarray((rgb + noise).astype(np.uint8)).save(out, "JPEG", quality=85)
    return out.getvalue()


@pytest.fixture(scope="module")
def hx(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    script = tmp_path_factory.mktemp("sim") / "script.jsonl"
    script.write_text(json.dumps({"question": QUESTION, "turns": _turns()}) + "\n")
    with stack(
        sim_env={"SIM_SCRIPT": str(script)},
        GATEWAY_IMAGE_READS_PER_MIN=READS_PER_MIN,
        GATEWAY_RATE_LIMIT_RPM=1000,
    ) as running:
        yield running


Crop = tuple[str, str]
"""A run's id and one of its crops' ids."""


@pytest.fixture(scope="module")
def crops(hx: Stack) -> dict[int, list[Crop]]:
    """Each key's crops: two runs' of the first key, one run's of the others."""

    async def run_of(key: int, seed: int) -> list[Crop]:
        async with httpx.AsyncClient(
            base_url=hx.gateway, headers=hx.headers(key), timeout=180
        ) as http:
            files = {"image": ("photo.jpg", photo(seed), "image/jpeg")}
            asked = await http.post("/v1/ask", data={"question": QUESTION}, files=files)
            assert asked.status_code == 200, asked.text
            run_id = asked.json()["id"]
            events = (await http.get(f"/v1/runs/{run_id}/events")).text
        ids = [
            region["image_id"]
            for block in events.split("\n\n")
            if "event: tool.started" in block
            for line in block.splitlines()
            if line.startswith("data: ")
            for region in json.loads(line[6:])["regions"] or []
            if region["error"] is None
        ]
        assert len(ids) == CALLS * BOXES
        return [(run_id, image_id) for image_id in ids]

    async def all_runs() -> list[list[Crop]]:
        return await asyncio.gather(*(run_of(key, seed) for seed, key in enumerate((0, 0, 1, 2))))

    a, a_more, b, c = asyncio.run(all_runs())
    return {0: a + a_more, 1: b, 2: c}


@pytest.fixture
async def http(hx: Stack) -> AsyncIterator[httpx.AsyncClient]:
    limits = httpx.Limits(max_connections=None, max_keepalive_connections=None)
    async with httpx.AsyncClient(base_url=hx.gateway, timeout=120, limits=limits) as client:
        yield client


Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]


async def metrics(http: httpx.AsyncClient) -> Samples:
    text = (await http.get("/metrics")).text
    return {
        (sample.name, tuple(sorted(sample.labels.items()))): sample.value
        for family in text_string_to_metric_families(text)
        for sample in family.samples
        if sample.name.startswith(("hypereyes_recut", "hypereyes_gateway_rejections"))
    }


def value(seen: Samples, name: str, **labels: str) -> float:
    return seen.get((name, tuple(sorted(labels.items()))), 0.0)


def outcome(seen: Samples, name: str) -> float:
    return value(seen, "hypereyes_recut_crops_total", outcome=name)


async def test_one_keys_flood_of_crop_reads_leaves_another_keys_crop_answered(
    hx: Stack, http: httpx.AsyncClient, crops: dict[int, list[Crop]]
) -> None:
    """Key A asks for 300 crops of its run at once; key B, once A's crops fill the queue,
    for one of its own: B's is answered while A's are still being cut (it waits behind
    about one cut of A's, not all of them), A gets 429s past its rate with Retry-After, and
    every crop answered was a real re-cut. Before this, B's crop got a 503 (the queue
    full of A's), or waited behind every one of A's."""

    async def read(key: int, crop: Crop) -> httpx.Response:
        run_id, image_id = crop
        return await http.get(f"/v1/runs/{run_id}/images/{image_id}", headers=hx.headers(key))

    before = await metrics(http)
    began = time.perf_counter()
    alone = await read(1, crops[1][0])
    alone_s = time.perf_counter() - began
    assert alone.status_code == 200 and alone.headers["content-type"] == "image/png"

    busy = asyncio.Event()

    async def flooding(crop: Crop) -> httpx.Response:
        response = await read(0, crop)
        if response.status_code == 503:
            busy.set()
        return response

    flood = [asyncio.create_task(flooding(crop)) for crop in crops[0]]

    async def queue_full() -> bool:
        waiting = value(await metrics(http), "hypereyes_recut_waiting")
        return busy.is_set() or waiting >= 24

    await eventually(queue_full, timeout_s=60, what="key A's crops to fill the queue")
    began = time.perf_counter()
    during = await read(1, crops[1][1])
    during_s = time.perf_counter() - began
    a_left = sum(not task.done() for task in flood)
    print(f"key B's crop: {alone_s:.2f} s alone, {during_s:.2f} s in key A's flood")
    assert during.status_code == 200, during.text
    assert a_left > 0, "key B's crop was answered only once key A's flood had ended"
    assert during_s < 30  # loose: B waits for a cut or two of A's, not for its queue

    replies = await asyncio.gather(*flood)
    statuses = [reply.status_code for reply in replies]
    assert set(statuses) <= {200, 429, 503}, sorted(set(statuses))
    limited = [reply for reply in replies if reply.status_code == 429]
    # A minute's worth at once, then one every 0.6 s: most of the 300 are over the rate.
    assert len(limited) >= 300 - READS_PER_MIN - 60, statuses.count(429)
    for reply in limited:
        assert int(reply.headers["retry-after"]) >= 1
        message = reply.json()["error"]["message"]
        assert f"{READS_PER_MIN} image reads per minute" in message, message
    assert all("retry-after" in r.headers for r in replies if r.status_code == 503)
    answered = statuses.count(200)
    assert answered >= 2

    after = await metrics(http)
    rejected = "hypereyes_gateway_rejections_total"
    counted = value(after, rejected, reason="image_reads")
    assert counted - value(before, rejected, reason="image_reads") == len(limited)
    # Every crop answered was cut again (B's two and A's), none came from the cache.
    assert outcome(after, "cut") - outcome(before, "cut") == answered + 2
    assert outcome(after, "cached") == outcome(before, "cached")


async def test_a_crop_whose_client_left_while_it_waited_is_dropped_uncut(
    hx: Stack, http: httpx.AsyncClient, crops: dict[int, list[Crop]]
) -> None:
    """Key C asks for 30 crops at once, then for one more on a connection it closes while
    that one waits behind its others: it leaves the queue (counted), and is never cut."""
    run_id = crops[2][0][0]
    ids = [image_id for _, image_id in crops[2]]
    before = await metrics(http)
    asked = value(before, "hypereyes_recut_asked_total")

    async def read(image_id: str) -> httpx.Response:
        return await http.get(f"/v1/runs/{run_id}/images/{image_id}", headers=hx.headers(2))

    filling = [asyncio.create_task(read(image_id)) for image_id in ids[:30]]

    async def asked_for(count: int) -> bool:
        return value(await metrics(http), "hypereyes_recut_asked_total") >= asked + count

    await eventually(lambda: asked_for(30), timeout_s=60, what="the 30 crops to be asked")
    host, _, port = hx.gateway.removeprefix("http://").rpartition(":")
    _, writer = await asyncio.open_connection(host, int(port))
    request = (
        f"GET /v1/runs/{run_id}/images/{ids[30]} HTTP/1.1\r\nHost: {host}\r\n"
        f"Authorization: Bearer {hx.keys[2]}\r\n\r\n"
    )
    writer.write(request.encode())
    await writer.drain()
    await eventually(lambda: asked_for(31), timeout_s=30, what="the last crop to be asked")
    writer.close()  # the client leaves while its crop waits behind the others
    await writer.wait_closed()

    async def dropped() -> bool:
        seen = await metrics(http)
        return outcome(seen, "abandoned_waiting") > outcome(before, "abandoned_waiting")

    await eventually(dropped, timeout_s=30, what="the abandoned crop to leave the queue")
    replies = await asyncio.gather(*filling)
    assert [reply.status_code for reply in replies] == [200] * 30

    async def drained() -> bool:
        return value(await metrics(http), "hypereyes_recut_waiting") == 0

    await eventually(drained, timeout_s=30, what="the queue to drain")
    after = await metrics(http)
    assert outcome(after, "cut") - outcome(before, "cut") == 30  # not 31
    assert outcome(after, "abandoned_waiting") - outcome(before, "abandoned_waiting") == 1
    assert outcome(after, "abandoned_cutting") == outcome(before, "abandoned_cutting")
