"""`hypereyes ask [IMAGE …] "QUESTION"`: ask the gateway and watch the run live (images
are optional: a text-only question, or a `--session` follow-up, is asked the same way).

Each round's reasoning, the regions and queries it searched and what came back, then
the answer with its tokens, rounds and latency; `--json` prints the final answer object
for scripts instead. The key comes from `--key`, `HYPEREYES_API_KEY`, or the development
key `hypereyes up` made.
"""

import json
import os
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, TextIO

import httpx
from pydantic import ValidationError

from hypereyes.errors import error_message
from hypereyes_api.events import (
    EVENT,
    Event,
    ModelOutput,
    RunError,
    ToolFinished,
    ToolStarted,
)
from hypereyes_cli.up import DEV_KEY_FILE


class AskError(Exception):
    """What went wrong, for the user."""


def api_key(explicit: str | None, *, flag: str = "--key") -> str:
    key = explicit or os.environ.get("HYPEREYES_API_KEY")
    if key:
        return key
    if DEV_KEY_FILE.exists():
        return DEV_KEY_FILE.read_text().strip()
    raise AskError(
        f"no API key: pass {flag}, set HYPEREYES_API_KEY, or run where `hypereyes up` ran "
        f"(its key is {DEV_KEY_FILE})"
    )


def ask(
    url: str,
    key: str,
    images: list[Path],
    question: str,
    *,
    session: str | None = None,
    as_json: bool = False,
    out: TextIO = sys.stdout,
) -> dict[str, Any]:
    """Stream one run from the gateway, printing it as it goes; returns the final answer."""
    # Every field a part of a multipart form, images or not: with no file httpx would
    # send a url-encoded form, which the gateway refuses (415).
    fields = {"question": question, "options": json.dumps({"stream": True})}
    if session:
        fields["session_id"] = session
    parts = [(name, (None, value.encode())) for name, value in fields.items()]
    files = [("image", (p.name, _read(p), "application/octet-stream")) for p in images]
    headers = {"Authorization": f"Bearer {key}", "Accept": "text/event-stream"}
    final: dict[str, Any] = {}
    try:
        with httpx.stream(
            "POST",
            f"{url.rstrip('/')}/v1/ask",
            files=[*parts, *files],
            headers=headers,
            timeout=httpx.Timeout(30, read=None),
        ) as response:
            if response.status_code != 200:
                response.read()
                raise AskError(_error(response))
            for kind, data in _frames(response.iter_lines()):
                if kind == "run.finished":
                    final = json.loads(data)
                elif not as_json:
                    _show(_event(data), out)
    except httpx.HTTPError as exc:
        raise AskError(f"the gateway at {url} can't be reached ({type(exc).__name__})") from None
    if as_json:
        print(json.dumps(final, ensure_ascii=False, indent=2), file=out)
    else:
        _summary(final, out)
    return final


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise AskError(f"{path}: {exc.strerror}") from None


def _error(response: httpx.Response) -> str:
    return f"the gateway refused ({response.status_code}): {error_message(response.content)}"


def _frames(lines: Iterable[str]) -> Iterator[tuple[str, str]]:
    """Server-Sent Events as (event, data) pairs; keep-alive comments skipped."""
    kind, data = None, None
    for line in lines:
        if line.startswith("event: "):
            kind = line[7:]
        elif line.startswith("data: "):
            data = line[6:]
        elif not line and kind and data is not None:
            yield kind, data
            kind, data = None, None


def _event(data: str) -> Event | None:
    try:
        return EVENT.validate_json(data)
    except ValidationError:
        return None  # a newer gateway's event: nothing to show for it


def _show(event: Event | None, out: TextIO) -> None:
    match event:
        case ModelOutput(turn=turn, reason=reason):
            print(f"\n[turn {turn + 1}] {(reason or '').strip()}", file=out)
        case ToolStarted(name=name, image_id=image_id, regions=regions, queries=queries):
            if regions is not None:
                boxes = ", ".join(f"{r.image_id} {_box(r.box)}" for r in regions)
                print(f"  → {name} {image_id}: {boxes}", file=out)
            elif queries is not None:
                print(f"  → {name}: {'; '.join(queries)}", file=out)
            else:
                print(f"  → {name} {image_id or ''}".rstrip(), file=out)
        case ToolFinished(searches=searches):
            for search in searches:
                found = (
                    f"failed: {search.error}" if search.error else f"{len(search.results)} results"
                )
                print(f"    {search.target}: {found}", file=out)
        case RunError(message=message):
            print(f"error: {message}", file=out)
    out.flush()


def _box(box: list[float] | None) -> str:
    return "[" + ", ".join(f"{v:g}" for v in box) + "]" if box else "(unreadable box)"


def _summary(final: dict[str, Any], out: TextIO) -> None:
    print(f"\n{final.get('answer') or '(no answer: ' + str(final.get('error')) + ')'}", file=out)
    usage, latency = final.get("usage") or {}, final.get("latency_ms") or {}
    print(
        f"\n{final.get('status')} · {usage.get('total_tokens', 0):,} tokens "
        f"({usage.get('prompt_tokens', 0):,} prompt, {usage.get('completion_tokens', 0):,} "
        f"completion) · {final.get('tool_rounds', 0)} rounds, {final.get('tool_invocations', 0)} "
        f"searches · {latency.get('total', 0) / 1000:.1f} s · session {final.get('session_id')}",
        file=out,
    )
