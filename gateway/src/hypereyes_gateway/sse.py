"""Server-Sent Events: frames with `id:` (a run's event id, for `Last-Event-ID`), and a
keep-alive comment when a run is quiet, so proxies don't close the stream."""

import asyncio
import contextlib
import json
from collections.abc import AsyncIterator
from typing import Any, TypeVar

from fastapi.sse import KEEPALIVE_COMMENT, format_sse_event
from pydantic import BaseModel

T = TypeVar("T")
KEEPALIVE_S = 15.0


def frame(event: str | None, data: BaseModel | dict[str, Any], *, id: str | None = None) -> bytes:
    """One event: `data` as JSON (a model as its JSON, None fields kept)."""
    text = (
        data.model_dump_json()
        if isinstance(data, BaseModel)
        else json.dumps(data, ensure_ascii=False, separators=(",", ":"))
    )
    return format_sse_event(data_str=text, event=event, id=id)


def done() -> bytes:
    """OpenAI's end of stream."""
    return format_sse_event(data_str="[DONE]")


async def with_keepalive(
    items: AsyncIterator[T], every_s: float = KEEPALIVE_S
) -> AsyncIterator[T | bytes]:
    """`items`, with `KEEPALIVE_COMMENT` in between when none came for `every_s`."""
    pending: asyncio.Task[T] | None = None
    try:
        while True:
            if pending is None:
                pending = asyncio.ensure_future(anext(items))
            finished, _ = await asyncio.wait({pending}, timeout=every_s)
            if not finished:
                yield KEEPALIVE_COMMENT
                continue
            try:
                item = pending.result()
            except StopAsyncIteration:
                return
            pending = None
            yield item
    finally:
        if pending is not None and not pending.done():
            pending.cancel()
            with contextlib.suppress(asyncio.CancelledError, StopAsyncIteration):
                await pending
