"""A run's images by id (`img_N`), for clients that show them (the run viewer's crops).

An input is served as it was stored. A crop is cut again, as the worker cut it, from its
parent and its box as the call's `tool.started` event gives them, so a crop can be shown
as soon as its search starts, before any checkpoint names it; the event's box is the
model's clamped to [0, 1], which cuts the same pixels.
"""

import asyncio
import io
import re
import threading
from collections import OrderedDict, deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from opentelemetry import trace
from PIL import Image
from prometheus_client import Counter, Gauge

from hypereyes.images import ImageError, crop_box, crop_source, decode_image, encode_png
from hypereyes.imagestore import ImageStore
from hypereyes_api.events import ToolStarted
from hypereyes_api.runs import RunInfo
from hypereyes_orchestrator.store import RunStore

IMAGE_ID = re.compile(r"^img_(\d{1,4})$")
_MEDIA_TYPES = {"JPEG": "image/jpeg", "PNG": "image/png", "WEBP": "image/webp"}
_MEDIA_TYPES |= {"GIF": "image/gif", "BMP": "image/bmp"}


_tracer = trace.get_tracer(__name__)


class ImagesBusy(Exception):
    """As many crops as the process allows are being cut again, and as many wait: retry."""


# In the process that serves the images (a gateway replica): its /metrics.
ASKED = Counter(
    "hypereyes_recut_asked_total",
    "Crops asked to be cut again (not in the cache when asked): each ends in one outcome of "
    "hypereyes_recut_crops_total.",
)
RECUTS = Counter(
    "hypereyes_recut_crops_total",
    "Crops asked to be cut again, by outcome: `cut`; `cached` (at its turn, another request "
    "had just cut it); `busy` (refused, the queue full, or pushed out of it by a tenant "
    "waiting less); `abandoned_waiting` (its client left while it waited: it left the "
    "queue); `abandoned_cutting` (its client left during the cut: stopped at its next "
    "step); `failed` (its input expired, or it could not be cut).",
    ["outcome"],
)
WAITING = Gauge(
    "hypereyes_recut_waiting",
    "Crops waiting for their turn to be cut again; a gateway's processes summed.",
    multiprocess_mode="livesum",
)


class _Abandoned(Exception):
    """The cut's caller left: the thread stops before its next step."""


class Recutter:
    """Cuts crops again, `at_once` at a time (each decodes its whole input: up to 40 M
    pixels), at most `waiting` waiting, and keeps the newest PNGs up to `cache_bytes`.

    Fair between tenants (the gateway's API keys): each waits in a queue of its own, and a
    freed slot goes to the tenants in turn, so a tenant's cut waits for at most one cut of
    each other tenant waiting (beside its own earlier ones). When `waiting` wait in all, a
    newcomer pushes out the newest waiter of the tenant that waits most (which gets
    ImagesBusy), unless it would then wait as much itself (then it gets ImagesBusy): one
    tenant can't hold every place. A waiter holds no image (its input is read at its turn).

    A caller cancelled while it waits leaves its queue; one cancelled during its cut (a
    thread: it can't be interrupted) stops it at its next step (after the decode, between
    crops, before the encode), and the slot stays taken until the thread is done, so no
    more than `at_once` cuts ever run."""

    def __init__(self, *, at_once: int = 2, waiting: int = 32, cache_bytes: int = 32 << 20):
        self._at_once = at_once
        self._cutting = 0
        self._queues: dict[str, deque[asyncio.Future[None]]] = {}
        """Each tenant's waiters, oldest first; the dict's order is the tenants' turns."""
        self._waiting = 0
        self._max_waiting = waiting
        self._cache: OrderedDict[tuple[str, str], bytes] = OrderedDict()
        self._cache_bytes = cache_bytes
        self._cached = 0

    @property
    def waiting(self) -> int:
        return self._waiting

    async def png(
        self,
        key: tuple[str, str],
        read: Callable[[], Awaitable[bytes]],
        crops: list[str],
        cuts: dict[str, "_Cut"],
        *,
        tenant: str = "",
    ) -> bytes:
        """The crop `key` cut again from the input `read` gives (read at its turn), by
        `crops` in turn, in `tenant`'s queue; raises ImagesBusy when it can't wait."""
        ASKED.inc()
        await self._turn(tenant)
        thread: asyncio.Future[bytes] | None = None
        stop = threading.Event()
        try:
            png = self.cached(key)
            if png is not None:
                RECUTS.labels("cached").inc()
                return png
            data = await read()
            thread = asyncio.ensure_future(asyncio.to_thread(_recut, data, crops, cuts, stop))
            thread.add_done_callback(self._thread_done)
            png = await asyncio.shield(thread)
        except asyncio.CancelledError:  # its turn had come: what is left of it is dropped
            stop.set()
            RECUTS.labels("abandoned_cutting").inc()
            raise
        except Exception:
            RECUTS.labels("failed").inc()
            raise
        finally:
            if thread is None:  # no thread took the slot: it is free now
                self._release()
        self._keep(key, png)
        RECUTS.labels("cut").inc()
        return png

    async def _turn(self, tenant: str) -> None:
        """Wait for a slot in `tenant`'s queue (at once while one is free and none wait)."""
        if self._cutting < self._at_once and not self._queues:
            self._cutting += 1
            return
        if self._waiting >= self._max_waiting:
            self._push_out(tenant)
        waiter: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._queues.setdefault(tenant, deque()).append(waiter)
        self._count(1)
        try:
            await waiter
        except asyncio.CancelledError:
            if waiter.cancelled():  # out of the queue; the next turn skips it if it's there
                self._forget(tenant, waiter)
                RECUTS.labels("abandoned_waiting").inc()
            elif waiter.exception() is None:  # its turn came as it was cancelled: pass it on
                self._release()
            raise

    def _push_out(self, tenant: str) -> None:
        """Room for one more of `tenant`'s: the newest of the longest queue, if longer than
        `tenant`'s would be; else ImagesBusy."""
        mine = len(self._queues.get(tenant, ()))
        longest = max(self._queues, key=lambda other: len(self._queues[other]))
        busy = ImagesBusy(f"{self._waiting} crops are waiting to be cut again; retry")
        RECUTS.labels("busy").inc()
        if len(self._queues[longest]) <= mine + 1:
            raise busy
        queue = self._queues[longest]
        queue.pop().set_exception(busy)
        self._count(-1)
        if not queue:
            del self._queues[longest]

    def _release(self) -> None:
        """A slot is free: to the next tenant's oldest waiter, that tenant then last."""
        while self._queues:
            tenant = next(iter(self._queues))
            queue = self._queues.pop(tenant)
            waiter = queue.popleft()
            self._count(-1)
            if queue:
                self._queues[tenant] = queue
            if not waiter.done():  # not cancelled since
                waiter.set_result(None)
                return
        self._cutting -= 1

    def _forget(self, tenant: str, waiter: asyncio.Future[None]) -> None:
        queue = self._queues.get(tenant)
        if queue is None or waiter not in queue:
            return
        queue.remove(waiter)
        self._count(-1)
        if not queue:
            del self._queues[tenant]

    def _count(self, change: int) -> None:
        self._waiting += change
        WAITING.inc(change)

    def _thread_done(self, thread: "asyncio.Future[bytes]") -> None:
        """The cut's thread returned: its slot is free (its result taken or dropped)."""
        if not thread.cancelled():
            thread.exception()  # retrieved: an abandoned cut's is nobody's
        self._release()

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
    store: RunStore,
    images: ImageStore,
    recutter: Recutter,
    run: RunInfo,
    image_id: str,
    *,
    tenant: str = "",
) -> RunImage:
    """`image_id` of the run (as its caller read it): raises RunNotFound for a run gone
    since, ImageNotFound for no such image, ImagesBusy when too many crops are being cut
    again; a crop waits for its turn in `tenant`'s queue (`Recutter`)."""
    run_id = run.id
    match = IMAGE_ID.match(image_id)
    if match is None:
        raise ImageNotFound(f"{image_id!r} is not an image id such as img_0")
    inputs = run.request.images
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
    sha256 = inputs[int(source[1])]
    attributes: dict[str, str | int] = {"run.id": run_id, "image.id": image_id}
    attributes["image.crops"] = len(chain) - 1  # cuts from the input down to this one
    with _tracer.start_as_current_span("recut crop", attributes=attributes):
        png = await recutter.png(
            (run_id, image_id),
            lambda: _input(images, sha256, chain[0]),
            chain[1:],
            cuts,
            tenant=tenant,
        )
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


def _recut(
    data: bytes, crops: list[str], cuts: dict[str, _Cut], stop: threading.Event | None = None
) -> bytes:
    """The input decoded as a run decodes it, then each crop of `crops` cut in turn; once
    `stop` is set, nothing more (raises _Abandoned)."""

    def go_on() -> None:
        if stop is not None and stop.is_set():
            raise _Abandoned

    try:
        image = crop_source(decode_image(data).image)
        for image_id in crops:
            go_on()
            image = crop_box(image, cuts[image_id].box)
        go_on()
        return encode_png(image)
    except (ImageError, OSError, ValueError) as exc:
        raise ImageNotFound(f"{crops[-1]} can't be cut again: {exc}") from None


def _media_type(data: bytes) -> str:
    try:
        with Image.open(io.BytesIO(data)) as opened:
            return _MEDIA_TYPES.get(opened.format or "", "application/octet-stream")
    except (OSError, Image.DecompressionBombError):
        return "application/octet-stream"
