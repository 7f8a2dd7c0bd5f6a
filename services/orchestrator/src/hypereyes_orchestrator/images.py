"""A run's images by id (`img_N`), for clients that show them (the run viewer's crops).

An input is served as it was stored. A crop is cut again, as the worker cut it, from its
parent and its box as the call's `tool.started` event gives them, so a crop can be shown
as soon as its search starts, before any checkpoint names it; the event's box is the
model's clamped to [0, 1], which cuts the same pixels.
"""

import asyncio
import io
import re
from collections import OrderedDict
from dataclasses import dataclass

from opentelemetry import trace
from PIL import Image

from hypereyes.images import ImageError, crop_box, crop_source, decode_image, encode_png
from hypereyes.imagestore import ImageStore
from hypereyes_orchestrator.events import ToolStarted
from hypereyes_orchestrator.store import RunStore

IMAGE_ID = re.compile(r"^img_(\d{1,4})$")
_MEDIA_TYPES = {"JPEG": "image/jpeg", "PNG": "image/png", "WEBP": "image/webp"}
_MEDIA_TYPES |= {"GIF": "image/gif", "BMP": "image/bmp"}


_tracer = trace.get_tracer(__name__)


class ImagesBusy(Exception):
    """As many crops as the process allows are being cut again, and as many wait: retry."""


class Recutter:
    """Cuts crops again, a few at a time (each decodes its whole input: up to 40 M pixels),
    a bounded number waiting, and keeps the newest PNGs up to `cache_bytes`."""

    def __init__(self, *, at_once: int = 2, waiting: int = 32, cache_bytes: int = 32 << 20):
        self._slots = asyncio.Semaphore(at_once)
        self._waiting = 0
        self._max_waiting = waiting
        self._cache: OrderedDict[tuple[str, str], bytes] = OrderedDict()
        self._cache_bytes = cache_bytes
        self._cached = 0

    async def png(
        self, key: tuple[str, str], data: bytes, crops: list[str], cuts: dict[str, "_Cut"]
    ) -> bytes:
        if self._waiting >= self._max_waiting:
            raise ImagesBusy(f"{self._waiting} crops are waiting to be cut again; retry")
        self._waiting += 1
        try:
            async with self._slots:
                png = await asyncio.to_thread(_recut, data, crops, cuts)
        finally:
            self._waiting -= 1
        self._keep(key, png)
        return png

    def cached(self, key: tuple[str, str]) -> bytes | None:
        found = self._cache.get(key)
        if found is not None:
            self._cache.move_to_end(key)
        return found

    def _keep(self, key: tuple[str, str], png: bytes) -> None:
        if len(png) > self._cache_bytes or key in self._cache:
            return
        self._cache[key] = png
        self._cached += len(png)
        while self._cached > self._cache_bytes:
            _, dropped = self._cache.popitem(last=False)
            self._cached -= len(dropped)


class ImageNotFound(LookupError):
    """The run has no such image (not issued yet, a box that could not be cut, or expired)."""


@dataclass(frozen=True)
class RunImage:
    data: bytes
    media_type: str
    crop: bool = False
    """Cut again for this request (an input is read as stored)."""


@dataclass(frozen=True)
class _Cut:
    parent: str
    box: list[float]


async def run_image(
    store: RunStore, images: ImageStore, recutter: Recutter, run_id: str, image_id: str
) -> RunImage:
    """`image_id` of the run: raises RunNotFound for no such run, ImageNotFound for no such
    image, ImagesBusy when too many crops are being cut again."""
    match = IMAGE_ID.match(image_id)
    if match is None:
        raise ImageNotFound(f"{image_id!r} is not an image id such as img_0")
    inputs = (await store.info(run_id)).request.images
    number = int(match[1])
    if number < len(inputs):
        data = await _input(images, inputs[number], image_id)
        return RunImage(data, _media_type(data))
    cached = recutter.cached((run_id, image_id))
    if cached is not None:
        return RunImage(cached, "image/png", crop=True)
    cuts = await _cuts(store, run_id)
    if image_id not in cuts:
        raise ImageNotFound(f"the run has no image {image_id} (yet)")
    chain = _lineage(image_id, cuts)
    source = IMAGE_ID.match(chain[0])
    if source is None or int(source[1]) >= len(inputs):
        raise ImageNotFound(f"{image_id} is cut from {chain[0]}, which is not an input")
    data = await _input(images, inputs[int(source[1])], chain[0])
    attributes: dict[str, str | int] = {"run.id": run_id, "image.id": image_id}
    attributes["image.crops"] = len(chain) - 1  # cuts from the input down to this one
    with _tracer.start_as_current_span("recut crop", attributes=attributes):
        png = await recutter.png((run_id, image_id), data, chain[1:], cuts)
    return RunImage(png, "image/png", crop=True)


async def _input(images: ImageStore, sha256: str, image_id: str) -> bytes:
    data = await images.get(sha256)
    if data is None:
        raise ImageNotFound(f"the run's {image_id} has expired from the image store")
    return data


async def _cuts(store: RunStore, run_id: str) -> dict[str, _Cut]:
    """Every crop the run's events have planned so far: its parent and box."""
    cuts: dict[str, _Cut] = {}
    after = "0-0"
    while True:
        batch = await store.events(run_id, after)
        for event in batch.events:
            if isinstance(event.data, ToolStarted) and event.data.image_id:
                parent = event.data.image_id
                for region in event.data.regions or []:
                    if region.box is not None and region.error is None:
                        cuts[region.image_id] = _Cut(parent, region.box)
        if batch.ended or not batch.more:
            return cuts
        after = batch.last


def _lineage(image_id: str, cuts: dict[str, _Cut]) -> list[str]:
    """The input the crop comes from, then each crop down to `image_id`."""
    chain = [image_id]
    while chain[0] in cuts:
        chain.insert(0, cuts[chain[0]].parent)
        if len(chain) > len(cuts) + 1:
            raise ImageNotFound(f"{image_id}'s crops name each other in a loop")
    return chain


def _recut(data: bytes, crops: list[str], cuts: dict[str, _Cut]) -> bytes:
    """The input decoded as a run decodes it, then each crop of `crops` cut in turn."""
    try:
        image = crop_source(decode_image(data).image)
        for image_id in crops:
            image = crop_box(image, cuts[image_id].box)
        return encode_png(image)
    except (ImageError, OSError, ValueError) as exc:
        raise ImageNotFound(f"{crops[-1]} can't be cut again: {exc}") from None


def _media_type(data: bytes) -> str:
    try:
        with Image.open(io.BytesIO(data)) as opened:
            return _MEDIA_TYPES.get(opened.format or "", "application/octet-stream")
    except (OSError, Image.DecompressionBombError):
        return "application/octet-stream"
