"""A run's events as the lines a person reads: each round's reasoning, what it searched,
what came back. The OpenAI-compatible API streams them as `reasoning_content`."""

from typing import Any

from hypereyes.protocol.actions import parse_turn
from hypereyes_orchestrator.api import RunEvent

MAX_QUERY_CHARS = 80


def describe(event: RunEvent) -> str | None:
    """The text an event adds to the reasoning, or None (it adds nothing)."""
    data = event.data
    if event.type == "model.output":
        turn = parse_turn(str(data.get("text", "")))
        reason = (turn.reason or "").strip()
        calls = [_call(call.name, call.arguments) for call in turn.tool_calls]
        lines = ([reason] if reason else []) + [f"→ {c}" for c in calls]
        return "\n".join(lines) + "\n" if lines else None
    if event.type == "tool.finished":
        return "".join(_search(s) for s in data.get("searches", []))
    if event.type == "run.started" and int(data.get("attempt", 1)) > 1:
        return f"(resumed from turn {data.get('turn')} after a worker stopped)\n"
    return None


def _call(name: str, arguments: dict[str, Any]) -> str:
    if name == "image_search":
        area = arguments.get("area")
        where = f"{len(area)} regions of " if isinstance(area, list) else ""
        return f"image_search: {where}{arguments.get('image_id')}"
    if name == "text_search":
        queries = arguments.get("input")
        listed = queries if isinstance(queries, list) else [queries]
        return "text_search: " + "; ".join(_short(str(q)) for q in listed)
    return f"{name} (unknown tool)"


def _search(search: dict[str, Any]) -> str:
    target = _short(str(search.get("target", "?")))
    if search.get("error"):
        return f"  {target}: failed ({search['error']})\n"
    cached = ", cached" if search.get("cached") else ""
    return f"  {target}: {search.get('items', 0)} results{cached}\n"


def _short(text: str) -> str:
    return text if len(text) <= MAX_QUERY_CHARS else text[: MAX_QUERY_CHARS - 1] + "…"
