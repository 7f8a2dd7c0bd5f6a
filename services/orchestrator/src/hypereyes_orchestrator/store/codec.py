"""How the store writes values to Redis and reads them back, and reads that survive a
Redis restart."""

import json
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

from pydantic import ValidationError
from redis.exceptions import ConnectionError

from hypereyes_api.events import EVENT, RunEvent, RunFinished
from hypereyes_api.runs import RunResult
from hypereyes_orchestrator.store.keys import RUN_ID
from hypereyes_orchestrator.store.replies import Claim, Delivery

T = TypeVar("T")


async def read_again(read: Callable[[], Awaitable[T]]) -> T:
    """A read, again on a fresh connection when the first found its connection dead (every
    pooled one is, after Redis restarts): a follower catching up after the restart then
    reads, rather than failing. Reads only — a write may have been done before its
    connection died, and must not be done twice."""
    try:
        return await read()
    except ConnectionError:
        return await read()


def dumps(data: Any) -> str:
    return json.dumps(data, ensure_ascii=False, separators=(",", ":"))


def finished_event(result: RunResult) -> str:
    return RunFinished.model_validate(result, from_attributes=True).model_dump_json()


_CLAIMS: dict[int, Claim] = {-1: "lost", 0: "held", 1: "cancel"}


def claim_of(answer: Any) -> Claim:
    return _CLAIMS[int(answer)]


def event_of(entry: str, data: bytes | None) -> RunEvent | None:
    """An event read back (its id, its `data`); None for one that isn't ours."""
    if data is None:
        return None
    try:
        return RunEvent(id=entry, data=EVENT.validate_json(data))
    except ValidationError:
        return None  # not one of ours: skipped rather than ending the reader


def decode_live(message: bytes) -> RunEvent | None:
    """A message of a run's live channel (`{entry id} {data}`) as its event."""
    entry, _, data = message.partition(b" ")
    return event_of(entry.decode(errors="replace"), data)


def delivery_of(entry: bytes | str, fields: dict[bytes, bytes] | None) -> Delivery:
    run_id = (fields or {}).get(b"run", b"").decode(errors="replace")
    return Delivery(
        entry=text_of(entry),
        run_id=run_id if RUN_ID.match(run_id) else None,
        trace=_carrier((fields or {}).get(b"trace", b"{}")),
    )


def _carrier(trace: bytes) -> dict[str, str]:
    try:
        carrier = json.loads(trace)
    except ValueError:
        return {}
    return {str(k): str(v) for k, v in carrier.items()} if isinstance(carrier, dict) else {}


def text_of(value: bytes | str) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def seconds_of(ms: bytes | None) -> float | None:
    return int(ms) / 1000 if ms else None
