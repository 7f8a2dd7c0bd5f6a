"""A typed async client of the search adapter, for the orchestrator, RL rollouts, scripts.

async with SearchClient("http://127.0.0.1:8090") as search:
    response = await search.search([text("Eileen Collins"), image_bytes(png)], top_k=3)
    for result in response.results:
        print(result.error or [item.title for item in result.items])

An API key's recorded searches are read and deleted in Redis by
`hypereyes_search.recordings`, which the gateway imports without this module's HTTP stack.
"""

import base64
import json
import logging
from collections.abc import Sequence
from types import TracebackType
from typing import Self

import aiohttp
from opentelemetry import propagate
from pydantic import ValidationError
from tenacity import (
    AsyncRetrying,
    RetryCallState,
    retry_if_exception_type,
    stop_after_attempt,
    wait_random_exponential,
)

from hypereyes.http_session import HttpSession
from hypereyes.service_token import bearer, outgoing
from hypereyes_search.api import (
    CacheControl,
    Entry,
    ImageData,
    ImageEntry,
    ImageRef,
    SearchRequest,
    SearchResponse,
    TextEntry,
)

__all__ = [
    "CacheControl",
    "SearchClient",
    "SearchClientError",
    "image_bytes",
    "image_ref",
    "text",
]

log = logging.getLogger(__name__)


class SearchClientError(Exception):
    """The adapter refused the batch (4xx/5xx) or could not be reached."""

    def __init__(self, message: str, *, status: int | None = None, type: str | None = None):
        super().__init__(message)
        self.status = status
        self.type = type


def text(query: str) -> TextEntry:
    return TextEntry(text=query)


def image_bytes(data: bytes) -> ImageEntry:
    return ImageEntry(image=ImageData(data=base64.b64encode(data).decode()))


def image_ref(sha256: str) -> ImageEntry:
    """An image already stored at `hx:img:{sha256}` (see `hypereyes.imagestore`)."""
    return ImageEntry(image=ImageRef(ref=sha256))


CONNECTIONS = 100
"""Batches in flight at once to the adapter (each waits there for the upstream cap)."""
CONNECTION_ATTEMPTS = 5
"""Tries of a batch whose connection failed (refused, reset, closed before the answer):
a replica restarting or replaced behind its Service. Searching is a read, so trying again
is safe; a batch that timed out is not tried again."""
RETRY_BACKOFF_S = 0.2


class SearchClient:
    """`timeout_s` bounds a whole batch; keep it above the adapter's worst case per entry
    (queue wait + every SerpAPI attempt and backoff: about 155 s with the defaults).
    `token`: the service token sent (default: the first of `HYPEREYES_SERVICE_TOKEN`)."""

    def __init__(
        self, base_url: str, *, timeout_s: float = 300.0, token: str | None = None
    ) -> None:
        self._url = f"{base_url.rstrip('/')}/v1/search"
        self._http = HttpSession(
            limit=CONNECTIONS,
            timeout=aiohttp.ClientTimeout(total=timeout_s),
            headers=bearer(token or outgoing()),
        )

    async def search(
        self, entries: Sequence[Entry], *, top_k: int = 3, cache: CacheControl | None = None
    ) -> SearchResponse:
        """One result per entry, in order; a failed entry has `error` set, the rest stand.
        `cache` records into or replays from an evaluation's own cache."""
        request = SearchRequest(entries=list(entries), top_k=top_k, cache=cache)
        body = request.model_dump_json(exclude_none=True)
        headers = {"content-type": "application/json"}
        propagate.inject(headers)
        retrying = AsyncRetrying(
            stop=stop_after_attempt(CONNECTION_ATTEMPTS),
            wait=wait_random_exponential(multiplier=RETRY_BACKOFF_S, max=2),
            retry=retry_if_exception_type(aiohttp.ClientConnectionError),
            before_sleep=_log_retry,
            reraise=True,
        )
        try:
            async for attempt in retrying:
                with attempt:
                    status, content = await self._post(body, headers)
        except (aiohttp.ClientError, TimeoutError) as exc:
            raise SearchClientError(f"search adapter unreachable: {exc!r}") from exc
        if status != 200:
            raise _error(status, content)
        try:
            return SearchResponse.model_validate_json(content)
        except ValidationError as exc:
            raise SearchClientError(f"search adapter sent an invalid response: {exc}") from exc

    async def _post(self, body: str, headers: dict[str, str]) -> tuple[int, bytes]:
        async with self._http().post(self._url, data=body, headers=headers) as response:
            return response.status, await response.read()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()


def _log_retry(state: RetryCallState) -> None:
    """A batch tried again is told, with how long it had been going: a round that takes
    minutes shows where its time went."""
    error = state.outcome.exception() if state.outcome else None
    log.warning(
        "search adapter connection failed after %.1f s (%r); trying the batch again "
        "(attempt %d of %d)",
        state.seconds_since_start or 0.0,
        error,
        state.attempt_number + 1,
        CONNECTION_ATTEMPTS,
    )


def _error(status: int, content: bytes) -> SearchClientError:
    try:
        detail = json.loads(content)["error"]
        message, kind = str(detail["message"]), str(detail["type"])
    except (ValueError, KeyError, TypeError):
        message, kind = content[:200].decode(errors="replace") or f"HTTP {status}", None
    return SearchClientError(
        f"search adapter answered {status}: {message}", status=status, type=kind
    )
