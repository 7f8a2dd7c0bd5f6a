"""One tool round: every region and query of every tool call of a turn, searched at once.

UGS crops are cut from the registered (original-resolution) image; each box takes the
next image id whether it succeeds or not; all searches of the round go to the adapter in
one batch (split in chunks of its batch limit, sent concurrently); observations are
rendered by the run's profile.
"""

import asyncio
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from opentelemetry import trace
from PIL import Image

from hypereyes.images import ImageError, crop_box, search_thumbnail
from hypereyes.protocol import observations as obs
from hypereyes.protocol.actions import ToolCall
from hypereyes_orchestrator.api import SearchRecord, ToolRecord
from hypereyes_orchestrator.conversation import Parts, image_part
from hypereyes_orchestrator.state import Crop, ImageRegistry
from hypereyes_search.api import Entry, EntryResult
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
    invocations: int


@dataclass
class _Search:
    call: int
    target: str
    entry: Entry
    result: EntryResult | None = None
    error: str | None = None
    send: bool = True


async def run_round(
    calls: Sequence[ToolCall],
    registry: ImageRegistry,
    search: SearchClient,
    *,
    profile: obs.Profile,
    top_k: int,
    max_images: int,
) -> Round:
    searches: list[_Search] = []
    plans: list[Any] = []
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
            plans.append(
                await _plan(
                    index,
                    call,
                    registry=registry,
                    searches=searches,
                    attach=attach,
                    max_images=max_images,
                )
            )
        parts, _ = await asyncio.gather(_encode(attach), _search_all(search, searches, top_k))
    finally:
        for index, span in enumerate(spans):
            mine = [s for s in searches if s.call == index]
            span.set_attribute("hypereyes.invocations", sum(s.send for s in mine))
            span.set_attribute("hypereyes.failed", sum(s.error is not None for s in mine))
            span.end()
    pieces, records = [], []
    for index, (call, plan) in enumerate(zip(calls, plans, strict=True)):
        mine = [s for s in searches if s.call == index]
        pieces.append(_render(profile, call, plan, mine))
        records.append(
            ToolRecord(
                name=call.name,
                arguments=call.arguments,
                content=pieces[-1],
                searches=[_record(s) for s in mine],
            )
        )
    searched = sum(s.send for s in searches)
    return Round(
        "\n".join(pieces),
        attachments=parts,
        tools=records,
        invocations=searched,
    )


async def _plan(
    index: int,
    call: ToolCall,
    *,
    registry: ImageRegistry,
    searches: list[_Search],
    attach: dict[str, Image.Image],
    max_images: int,
) -> Any:
    """What to search for one call; returns what rendering needs besides the results."""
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
        return queries
    if call.name != "image_search":
        return None
    image_id = call.arguments.get("image_id")
    image = registry.get(image_id) if isinstance(image_id, str) else None
    if image is None:
        return ("invalid", str(image_id))
    area = call.arguments.get("area")
    if area is None:
        thumb = await asyncio.to_thread(search_thumbnail, image)
        searches.append(_Search(index, str(image_id), image_bytes(thumb)))
        return ("whole", image_id)
    boxes = area if isinstance(area, list) else []
    regions: list[tuple[str, bool]] = []
    not_attached: list[str] = []
    for number, box in enumerate(boxes):
        crop = await asyncio.to_thread(_crop, image, box) if number < MAX_REGIONS_PER_CALL else None
        if crop is None:
            regions.append((registry.add(None), False))
            continue
        cut, thumbnail, numbers = crop
        new_id = registry.add(cut, Crop(parent=image_id, box=numbers))
        regions.append((new_id, True))
        searches.append(_Search(index, new_id, image_bytes(thumbnail)))
        if registry.attached < max_images:
            attach[new_id] = cut
            registry.attached += 1
        else:
            not_attached.append(new_id)
    return ("regions", regions, not_attached)


def _crop(image: Image.Image, box: object) -> tuple[Image.Image, bytes, list[float]] | None:
    """The crop, its search thumbnail and its box; None for a box that fails (it keeps its
    id)."""
    if not isinstance(box, list) or any(isinstance(v, bool) for v in box):
        return None
    try:
        numbers = [float(v) for v in box]
        if not all(math.isfinite(v) for v in numbers):
            return None
        crop = crop_box(image, numbers)
    except (ImageError, TypeError, ValueError, OverflowError):
        return None
    return crop, search_thumbnail(crop), numbers


async def _encode(crops: dict[str, Image.Image]) -> Parts:
    encoded = await asyncio.gather(*(asyncio.to_thread(image_part, c) for c in crops.values()))
    return dict(zip(crops, encoded, strict=True))


async def _search_all(search: SearchClient, searches: list[_Search], top_k: int) -> None:
    sent = [s for s in searches if s.send]
    chunks = [sent[i : i + ADAPTER_BATCH] for i in range(0, len(sent), ADAPTER_BATCH)]

    async def one(chunk: list[_Search]) -> None:
        try:
            response = await search.search([s.entry for s in chunk], top_k=top_k)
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


def _render(profile: obs.Profile, call: ToolCall, plan: Any, mine: list[_Search]) -> str:
    if call.name == "text_search":
        return obs.text_results(profile, [(s.target, _results(s)) for s in mine])
    if plan is None:
        return obs.unknown_tool(profile, call.name)
    if plan[0] == "invalid":
        return obs.invalid_image_id(profile, plan[1])
    if plan[0] == "whole":
        return obs.whole_image_results(profile, plan[1], _results(mine[0]))
    by_id = {s.target: s for s in mine}
    regions = [
        obs.RegionOutcome(image_id, _results(by_id[image_id]) if ok else None)
        for image_id, ok in plan[1]
    ]
    return obs.region_results(profile, regions, not_attached=plan[2])


def _record(s: _Search) -> SearchRecord:
    items = len(s.result.items) if s.result is not None else 0
    cached = bool(s.result.cached) if s.result is not None else False
    return SearchRecord(target=s.target, items=items, cached=cached, error=s.error)
