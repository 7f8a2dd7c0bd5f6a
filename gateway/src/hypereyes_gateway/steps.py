"""A run's events as the lines a person reads: each round's reasoning, what it searched,
what came back. The OpenAI-compatible API streams them as `reasoning_content`."""

from hypereyes_api.events import (
    ModelOutput,
    RunEvent,
    RunStarted,
    SearchOutcome,
    ToolCall,
    ToolFinished,
)

MAX_QUERY_CHARS = 80


def describe(event: RunEvent) -> str | None:
    """The text an event adds to the reasoning, or None (it adds nothing)."""
    match event.data:
        case ModelOutput(reason=reason, tool_calls=calls):
            lines = ([reason.strip()] if reason and reason.strip() else []) + [
                f"→ {_call(call)}" for call in calls
            ]
            return "\n".join(lines) + "\n" if lines else None
        case ToolFinished(searches=searches):
            return "".join(_search(s) for s in searches) or None
        case RunStarted(attempt=attempt, turn=turn) if attempt > 1:
            return f"(resumed from turn {turn} after a worker stopped)\n"
    return None


def _call(call: ToolCall) -> str:
    if call.name == "image_search":
        area = call.arguments.get("area")
        where = f"{len(area)} regions of " if isinstance(area, list) else ""
        return f"image_search: {where}{call.arguments.get('image_id')}"
    if call.name == "text_search":
        queries = call.arguments.get("input")
        listed = queries if isinstance(queries, list) else [queries]
        return "text_search: " + "; ".join(_short(str(q)) for q in listed)
    return f"{call.name} (unknown tool)"


def _search(search: SearchOutcome) -> str:
    target = _short(search.target)
    if search.error:
        return f"  {target}: failed ({search.error})\n"
    cached = ", cached" if search.cached else ""
    return f"  {target}: {len(search.results)} results{cached}\n"


def _short(text: str) -> str:
    return text if len(text) <= MAX_QUERY_CHARS else text[: MAX_QUERY_CHARS - 1] + "…"
