"""The recutting of a run's crops: a few at a time, a bounded queue shared fairly between
tenants, cancelled cuts dropped, the newest kept."""

import asyncio
import io
import threading
from collections.abc import Awaitable, Callable

import pytest
from PIL import Image
from prometheus_client import REGISTRY

from hypereyes.images import encode_jpeg
from hypereyes_orchestrator import images
from hypereyes_orchestrator.images import ImagesBusy, Recutter, _Cut

CUTS = {"img_1": _Cut("img_0", [0.0, 0.0, 0.5, 0.5])}
DATA = encode_jpeg(Image.new("RGB", (800, 600), (10, 120, 200)))


def reader(
    name: str, turns: list[str], held: asyncio.Event | None = None
) -> Callable[[], Awaitable[bytes]]:
    """The input's bytes, noting whose turn came (a cut reads its input at its turn); with
    `held`, once it is set (the cut keeps its slot till then)."""

    async def read() -> bytes:
        turns.append(name)
        if held is not None:
            await held.wait()
        return DATA

    return read


def recuts(outcome: str) -> float:
    return REGISTRY.get_sample_value("hypereyes_recut_crops_total", {"outcome": outcome}) or 0.0


async def until(condition: Callable[[], bool]) -> None:
    for _ in range(1000):
        if condition():
            return
        await asyncio.sleep(0.005)
    raise TimeoutError("the condition never held")


def cut(
    recutter: Recutter,
    name: str,
    turns: list[str],
    tenant: str,
    held: asyncio.Event | None = None,
) -> "asyncio.Task[bytes]":
    read = reader(name, turns, held)
    return asyncio.create_task(recutter.png(("run", name), read, ["img_1"], CUTS, tenant=tenant))


async def test_crops_are_cut_a_few_at_a_time_and_a_full_queue_is_busy() -> None:
    recutter = Recutter(at_once=1, waiting=2)
    turns: list[str] = []
    held = asyncio.Event()
    first = cut(recutter, "img_1", turns, "a", held)
    second, third = (cut(recutter, f"img_{n}", turns, "a") for n in (2, 3))
    await until(lambda: recutter.waiting == 2)  # one cutting, two waiting
    with pytest.raises(ImagesBusy, match="2 crops are waiting"):
        await recutter.png(("run", "img_4"), reader("img_4", turns), ["img_1"], CUTS, tenant="a")
    held.set()
    png = await first
    assert Image.open(io.BytesIO(png)).size == (400, 300)
    await asyncio.gather(second, third)
    assert recutter.cached(("run", "img_1")) == png
    assert turns == ["img_1", "img_2", "img_3"] and recutter.waiting == 0


def flood(
    recutter: Recutter, turns: list[str], count: int, held: asyncio.Event
) -> "list[asyncio.Task[bytes]]":
    """`count` of A's crops, `a0`…: the first holds its slot until `held` is set, the
    others wait behind it."""
    first = cut(recutter, "a0", turns, "A", held)
    return [first, *(cut(recutter, f"a{n}", turns, "A") for n in range(1, count))]


async def test_tenants_take_turns_so_one_waits_behind_one_cut_of_each_other() -> None:
    """Eight of A's crops are in (one cutting, seven waiting) when B asks for one: B's is
    the third cut — after the one running and one of A's — not the ninth."""
    recutter = Recutter(at_once=1, waiting=16)
    turns: list[str] = []
    held = asyncio.Event()
    flooded = flood(recutter, turns, 8, held)
    await until(lambda: recutter.waiting == 7)
    mine = cut(recutter, "b0", turns, "B")
    await until(lambda: recutter.waiting == 8)
    held.set()
    await asyncio.gather(*flooded, mine)
    assert turns.index("b0") == 2, turns
    assert turns[:2] == ["a0", "a1"] and turns[3:] == [f"a{n}" for n in range(2, 8)]


async def test_a_full_queue_pushes_out_the_tenant_waiting_most() -> None:
    """The queue full of A's: B's crop takes the place of A's newest (A's gets ImagesBusy),
    and so does B's second; a third of B's would wait as much as A's, and is refused."""
    recutter = Recutter(at_once=1, waiting=4)
    turns: list[str] = []
    held = asyncio.Event()
    flooded = flood(recutter, turns, 5, held)
    await until(lambda: recutter.waiting == 4)
    busy = recuts("busy")
    b0 = cut(recutter, "b0", turns, "B")
    await until(flooded[4].done)
    b1 = cut(recutter, "b1", turns, "B")
    await until(flooded[3].done)
    with pytest.raises(ImagesBusy):
        await recutter.png(("run", "b2"), reader("b2", turns), ["img_1"], CUTS, tenant="B")
    for pushed in flooded[3:]:
        with pytest.raises(ImagesBusy):
            await pushed
    held.set()
    await asyncio.gather(*flooded[:3], b0, b1)
    assert sorted(turns) == ["a0", "a1", "a2", "b0", "b1"]
    assert recuts("busy") == busy + 3 and recutter.waiting == 0


async def test_a_cut_cancelled_while_it_waits_leaves_the_queue_uncut() -> None:
    recutter = Recutter(at_once=1, waiting=4)
    turns: list[str] = []
    held = asyncio.Event()
    first = cut(recutter, "a0", turns, "A", held)
    waiting = cut(recutter, "b0", turns, "B")
    await until(lambda: recutter.waiting == 1)
    abandoned = recuts("abandoned_waiting")
    waiting.cancel()
    with pytest.raises(asyncio.CancelledError):
        await waiting
    assert recutter.waiting == 0 and recuts("abandoned_waiting") == abandoned + 1
    held.set()
    await first
    after = cut(recutter, "c0", turns, "C")  # the slot is free again
    await after
    assert turns == ["a0", "c0"]  # b0's input was never read, nor cut


async def test_a_cut_cancelled_in_its_thread_stops_there_and_keeps_its_slot_until_then(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    recutter = Recutter(at_once=1, waiting=4)
    go, inside = threading.Event(), threading.Event()
    ended: list[str] = []
    real = images._recut

    def gated(data: bytes, crops: list[str], cuts: dict[str, _Cut], stop: threading.Event) -> bytes:
        inside.set()
        go.wait(10)
        try:
            png = real(data, crops, cuts, stop)
        except images._Abandoned:
            ended.append("stopped")
            raise
        ended.append("encoded")
        return png

    monkeypatch.setattr(images, "_recut", gated)
    turns: list[str] = []
    abandoned = recuts("abandoned_cutting")
    running = cut(recutter, "a0", turns, "A")
    await until(inside.is_set)
    running.cancel()
    with pytest.raises(asyncio.CancelledError):
        await running
    assert recuts("abandoned_cutting") == abandoned + 1
    after = cut(recutter, "b0", turns, "B")
    await until(lambda: recutter.waiting == 1)  # the thread still holds the slot
    go.set()
    await after
    assert ended == ["stopped", "encoded"] and turns == ["a0", "b0"]
    assert recutter.cached(("run", "a0")) is None


def test_the_cache_keeps_the_newest_within_its_bytes() -> None:
    recutter = Recutter(cache_bytes=10)
    for number in range(4):
        recutter._keep(("run", f"img_{number}"), b"x" * 4)
    assert recutter.cached(("run", "img_0")) is None
    assert recutter.cached(("run", "img_3")) == b"xxxx"
