"""One tool round: every region and query of every tool call of a turn, searched at once.

UGS crops are cut from the registered (original-resolution) image; each box takes the
next image id whether it succeeds or not; all searches of the round go to the adapter in
one batch (split in chunks of its batch limit, sent concurrently); observations are
rendered by the run's profile.
"""

import asyncio
import math
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import assert_never

from opentelemetry import trace
from PIL import Image

from hypereyes.images import ImageError, crop_box, search_thumbnail
from hypereyes.protocol import observations as obs
from hypereyes.protocol.actions import ToolCall
from hypereyes_api.events import Region, SearchOutcome, ToolStarted
from hypereyes_api.runs import SearchRecord, ToolRecord
from hypereyes_orchestrator.conversation import Parts, image_part
from hypereyes_orchestrator.state import Crop, ImageRegistry
from hypereyes_search.api import CacheControl, Entry, EntryResult
from hypereyes_search.client import SearchClient, SearchClientError, image_bytes, text

ADAPTER_BATCH = 32
MAX_REGIONS_PER_CALL = 50
"""Boxes past this in one call fail (they still take their ids): memory and fan-out stay
bounded whatever the model asks for."""
MAX_QUERIES_PER_CALL = 32
MAX_QUERY_CHARS = 1000
_tracer = trace.get_tracer(__name__)


@dataclass
class Round:
    content: str
    """The text of the observation (before the question and hint are added)."""
    attachments: Parts
    """The crops attached to the observation, in order."""
    tools: list[ToolRecord]
    outcomes: list[list[SearchOutcome]]
    """Per call, what each of its regions or queries found."""
    invocations: int


@dataclass
class _Search:
    call: int
    target: str
    entry: Entry
    result: EntryResult | None = None
    error: str | None = None
    send: bool = True


@dataclass(frozen=True)
class _Queries:
    """`text_search`: its queries, each one search."""

    queries: list[str]


@dataclass(frozen=True)
class _Whole:
    """`image_search` without `area`: the whole image, one search."""

    image_id: str


@dataclass(frozen=True)
class _Regions:
    """`image_search` with `area`: a crop per box, each one search."""

    image_id: str
    regions: list[Region]
    not_attached: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class _InvalidImage:
    image_id: str


@dataclass(frozen=True)
class _UnknownTool:
    name: str


_Plan = _Queries | _Whole | _Regions | _InvalidImage | _UnknownTool
Started = Callable[[list[ToolStarted]], Awaitable[None]]
"""Told what each call of the round will search, once the round is planned."""


async def run_round(
    calls: Sequence[ToolCall],
    registry: ImageRegistry,
    search: SearchClient,
    *,
    turn: int,
    profile: obs.Profile,
    top_k: int,
    max_images: int,
    started: Started,
    cache: CacheControl | None = None,
) -> Round:
    searches: list[_Search] = []
    plans: list[_Plan] = []
    attach: dict[str, Image.Image] = {}
    """Crops to attach, in order: encoded for the policy while the searches run."""
    # One span per call; they overlap, as the calls do: all are searched in one batch.
    spans = [
        _tracer.start_span(
            f"execute_tool {call.name}",
            attributes={"gen_ai.operation.name": "execute_tool", "gen_ai.tool.name": call.name},
        )
        for call in calls
    ]
    try:
        for index, call in enumerate(calls):
            plan = await _plan(index, call, registry, searches, attach, max_images=max_images)
            plans.append(plan)
        await started(
            [
                _started(turn, n, call, plan)
                for n, (call, plan) in enumerate(zip(calls, plans, strict=True))
            ]
        )
        parts, _ = await asyncio.gather(
            _encode(attach), _search_all(search, searches, top_k, cache)
        )
    finally:
        for index, span in enumerate(spans):
            mine = [s for s in searches if s.call == index]
            span.set_attribute("hypereyes.invocations", sum(s.send for s in mine))
            span.set_attribute("hypereyes.failed", sum(s.error is not None for s in mine))
            span.end()
    pieces, records, outcomes = [], [], []
    for index, (call, plan) in enumerate(zip(calls, plans, strict=True)):
        mine = [s for s in searches if s.call == index]
        pieces.append(_render(profile, plan, mine))
        records.append(
            ToolRecord(
                name=call.name,
                arguments=call.arguments,
                content=pieces[-1],
                searches=[_record(s) for s in mine],
            )
        )
        outcomes.append([_outcome(s) for s in mine])
    return Round(
        "\n".join(pieces),
        attachments=parts,
        tools=records,
        outcomes=outcomes,
        invocations=sum(s.send for s in searches),
    )


async def _plan(
    index: int,
    call: ToolCall,
    registry: ImageRegistry,
    searches: list[_Search],
    attach: dict[str, Image.Image],
    *,
    max_images: int,
) -> _Plan:
    """What to search for one call (added to `searches`), and what rendering needs."""
    if call.name == "text_search":
        queries = obs.text_queries(call.arguments.get("input"))
        for number, query in enumerate(queries):
            problem = None
            if number >= MAX_QUERIES_PER_CALL:
                problem = f"over the limit of {MAX_QUERIES_PER_CALL} queries in one call"
            elif len(query) > MAX_QUERY_CHARS:
                problem = f"the query is over {MAX_QUERY_CHARS} characters"
            # A query the adapter would refuse is failed here, so it can't sink its batch.
            searches.append(_Search(index, query, text(query), error=problem, send=problem is None))
        return _Queries(queries)
    if call.name != "image_search":
        return _UnknownTool(call.name)
    image_id = call.arguments.get("image_id")
    image = registry.get(image_id) if isinstance(image_id, str) else None
    if image is None or not isinstance(image_id, str):
        return _InvalidImage(str(image_id))
    area = call.arguments.get("area")
    if area is None:
        thumb = await asyncio.to_thread(search_thumbnail, image)
        searches.append(_Search(index, image_id, image_bytes(thumb)))
        return _Whole(image_id)
    plan = _Regions(image_id, [])
    boxes = area if isinstance(area, list) else []
    # All at once, on the thread pool: Pillow lets go of the GIL while it encodes.
    crops = await asyncio.gather(
        *(asyncio.to_thread(_crop, image, box) for box in boxes[:MAX_REGIONS_PER_CALL])
    )
    for number, box in enumerate(boxes):
        if number >= MAX_REGIONS_PER_CALL:
            error = f"over the limit of {MAX_REGIONS_PER_CALL} regions in one call"
            plan.regions.append(
                Region(image_id=registry.add(None), box=_normalised(box), error=error)
            )
            continue
        crop = crops[number]
        if isinstance(crop, str):
            plan.regions.append(
                Region(image_id=registry.add(None), box=_normalised(box), error=crop)
            )
            continue
        cut, thumbnail, numbers = crop
        new_id = registry.add(cut, Crop(parent=image_id, box=numbers))
        searches.append(_Search(index, new_id, image_bytes(thumbnail)))
        attached = registry.attached < max_images
        if attached:
            attach[new_id] = cut
            registry.attached += 1
        else:
            plan.not_attached.append(new_id)
        plan.regions.append(Region(image_id=new_id, box=_normalised(numbers), attached=attached))
    return plan


def _started(turn: int, number: int, call: ToolCall, plan: _Plan) -> ToolStarted:
    event = ToolStarted(turn=turn, call=number, name=call.name, arguments=call.arguments)
    match plan:
        case _Queries(queries):
            event.queries = queries
        case _Whole(image_id):
            event.image_id = image_id
        case _Regions(image_id, regions):
            event.image_id, event.regions = image_id, regions
        case _InvalidImage(image_id):
            event.error = f"no image {image_id!r} in this conversation"
        case _UnknownTool(name):
            event.error = f"no tool {name!r}: the tools are image_search and text_search"
        case _:
            assert_never(plan)
    return event


def _normalised(box: object) -> list[float] | None:
    """The box as numbers clamped to [0, 1], or None when it isn't four finite numbers."""
    if not isinstance(box, list) or len(box) != 4 or any(isinstance(v, bool) for v in box):
        return None
    try:
        numbers = [float(v) for v in box]
    except (TypeError, ValueError, OverflowError):
        return None
    if not all(math.isfinite(v) for v in numbers):
        return None
    return [min(max(v, 0.0), 1.0) for v in numbers]


def _crop(image: Image.Image, box: object) -> tuple[Image.Image, bytes, list[float]] | str:
    """The crop, its search thumbnail and its box; or why the box fails (it keeps its id)."""
    if not isinstance(box, list) or any(isinstance(v, bool) for v in box):
        return "a box is a list of four numbers [x1, y1, x2, y2]"
    try:
        numbers = [float(v) for v in box]
        if not all(math.isfinite(v) for v in numbers):
            return "a box's numbers must be finite"
        crop = crop_box(image, numbers)
    except ImageError as exc:
        return str(exc)
    except (TypeError, ValueError, OverflowError):
        return "a box is a list of four numbers [x1, y1, x2, y2]"
    return crop, search_thumbnail(crop), numbers


async def _encode(crops: dict[str, Image.Image]) -> Parts:
    encoded = await asyncio.gather(*(asyncio.to_thread(image_part, c) for c in crops.values()))
    return dict(zip(crops, encoded, strict=True))


async def _search_all(
    search: SearchClient, searches: list[_Search], top_k: int, cache: CacheControl | None
) -> None:
    sent = [s for s in searches if s.send]
    chunks = [sent[i : i + ADAPTER_BATCH] for i in range(0, len(sent), ADAPTER_BATCH)]

    async def one(chunk: list[_Search]) -> None:
        try:
            response = await search.search([s.entry for s in chunk], top_k=top_k, cache=cache)
        except SearchClientError as exc:
            for s in chunk:
                s.error = str(exc)
            return
        for s, result in zip(chunk, response.results, strict=True):
            s.result = result
            s.error = result.error.message if result.error else None

    await asyncio.gather(*(one(chunk) for chunk in chunks))


def _results(s: _Search) -> obs.Results:
    if s.error is not None or s.result is None:
        return obs.SearchFailed(s.error or "no result")
    return s.result.items


def _render(profile: obs.Profile, plan: _Plan, mine: list[_Search]) -> str:
    match plan:
        case _Queries():
            return obs.text_results(profile, [(s.target, _results(s)) for s in mine])
        case _UnknownTool(name):
            return obs.unknown_tool(profile, name)
        case _InvalidImage(image_id):
            return obs.invalid_image_id(profile, image_id)
        case _Whole(image_id):
            return obs.whole_image_results(profile, image_id, _results(mine[0]))
        case _Regions(_, regions, not_attached):
            by_id = {s.target: s for s in mine}
            outcomes = [
                obs.RegionOutcome(
                    r.image_id, _results(by_id[r.image_id]) if r.error is None else None
                )
                for r in regions
            ]
            return obs.region_results(profile, outcomes, not_attached=not_attached)
        case _:
            assert_never(plan)


def _record(s: _Search) -> SearchRecord:
    items = len(s.result.items) if s.result is not None else 0
    cached = bool(s.result.cached) if s.result is not None else False
    return SearchRecord(target=s.target, items=items, cached=cached, error=s.error)


def _outcome(s: _Search) -> SearchOutcome:
    result = s.result
    if s.error is not None or result is None:
        return SearchOutcome(target=s.target, error=s.error or "no result")
    return SearchOutcome(target=s.target, results=result.items, cached=result.cached)
