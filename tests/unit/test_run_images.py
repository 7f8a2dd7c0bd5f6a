"""The recutting of a run's crops: a few at a time, a bounded queue, the newest kept."""

import asyncio
import io

import pytest
from PIL import Image

from hypereyes.images import encode_jpeg
from hypereyes_orchestrator.images import ImagesBusy, Recutter, _Cut


def photo() -> bytes:
    return encode_jpeg(Image.new("RGB", (800, 600), (10, 120, 200)))


async def test_crops_are_cut_a_few_at_a_time_and_a_full_queue_is_busy() -> None:
    recutter = Recutter(at_once=1, waiting=2)
    cuts = {"img_1": _Cut("img_0", [0.0, 0.0, 0.5, 0.5])}
    data = photo()
    first = asyncio.create_task(recutter.png(("run", "img_1"), data, ["img_1"], cuts))
    second = asyncio.create_task(recutter.png(("run", "img_2"), data, ["img_1"], cuts))
    await asyncio.sleep(0)  # both are in: one cutting, one waiting
    with pytest.raises(ImagesBusy, match="2 crops are waiting"):
        await recutter.png(("run", "img_3"), data, ["img_1"], cuts)
    png = await first
    assert Image.open(io.BytesIO(png)).size == (400, 300)
    await second
    assert recutter.cached(("run", "img_1")) == png


def test_the_cache_keeps_the_newest_within_its_bytes() -> None:
    recutter = Recutter(cache_bytes=10)
    for number in range(4):
        recutter._keep(("run", f"img_{number}"), b"x" * 4)
    assert recutter.cached(("run", "img_0")) is None
    assert recutter.cached(("run", "img_3")) == b"xxxx"
