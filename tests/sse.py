"""Reading Server-Sent Events from a streamed httpx response, for tests and the campaign."""

from collections.abc import AsyncIterator

import httpx


async def frames(response: httpx.Response) -> AsyncIterator[tuple[str, str, str]]:
    """Each event as (event, id, data); comments (keep-alives) skipped."""
    event = event_id = ""
    data: list[str] = []
    async for line in response.aiter_lines():
        if not line:
            if data or event:
                yield event, event_id, "\n".join(data)
            event, event_id, data = "", "", []
        elif line.startswith("event:"):
            event = line[6:].strip()
        elif line.startswith("id:"):
            event_id = line[3:].strip()
        elif line.startswith("data:"):
            data.append(line[5:].removeprefix(" "))
