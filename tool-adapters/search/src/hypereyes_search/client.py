"""A typed async client of the search adapter, for the orchestrator, RL rollouts, scripts.

async with SearchClient("http://127.0.0.1:8090") as search:
    response = await search.search([text("Eileen Collins"), image_bytes(png)], top_k=3)
    for result in response.results:
        print(result.error or [item.title for item in result.items])
"""

import asyncio
import base64
from collections.abc import Sequence
from types import TracebackType
from typing import Self

import httpx
from opentelemetry import propagate
from pydantic import ValidationError

from hypereyes_search.api import (
    Entry,
    ImageData,
    ImageEntry,
    ImageRef,
    SearchRequest,
    SearchResponse,
    TextEntry,
)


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


class SearchClient:
    """`timeout_s` bounds a whole batch; keep it above the adapter's worst case per entry
    (queue wait + every SerpAPI attempt and backoff: about 155 s with the defaults)."""

    def __init__(
        self,
        base_url: str,
        *,
        timeout_s: float = 300.0,
        http: httpx.AsyncClient | None = None,
    ) -> None:
        self._http = http or httpx.AsyncClient(
            base_url=base_url.rstrip("/"),
            timeout=timeout_s,
            limits=httpx.Limits(max_connections=CONNECTIONS, max_keepalive_connections=CONNECTIONS),
        )
        # Batches past the pool's size wait here, not in httpx's pool, which matches every
        # queued request against every connection whenever one frees (quadratic).
        self._slots = asyncio.Semaphore(CONNECTIONS)

    async def search(self, entries: Sequence[Entry], *, top_k: int = 3) -> SearchResponse:
        """One result per entry, in order; a failed entry has `error` set, the rest stand."""
        body = SearchRequest(entries=list(entries), top_k=top_k).model_dump_json()
        headers = {"content-type": "application/json"}
        propagate.inject(headers)
        try:
            async with self._slots:
                response = await self._http.post("/v1/search", content=body, headers=headers)
        except httpx.HTTPError as exc:
            raise SearchClientError(f"search adapter unreachable: {exc!r}") from exc
        if response.status_code != 200:
            raise _error(response)
        try:
            return SearchResponse.model_validate_json(response.content)
        except ValidationError as exc:
            raise SearchClientError(f"search adapter sent an invalid response: {exc}") from exc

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


def _error(response: httpx.Response) -> SearchClientError:
    try:
        detail = response.json()["error"]
        message, kind = str(detail["message"]), str(detail["type"])
    except (ValueError, KeyError, TypeError):
        message, kind = response.text[:200] or response.reason_phrase, None
    return SearchClientError(
        f"search adapter answered {response.status_code}: {message}",
        status=response.status_code,
        type=kind,
    )
