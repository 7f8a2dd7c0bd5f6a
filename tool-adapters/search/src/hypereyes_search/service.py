"""One batch, end to end: validate every entry, read the cache, search the misses at once."""

import asyncio
import base64
import binascii
import logging
import time
from dataclasses import dataclass

from opentelemetry import trace

from hypereyes.images import ImageError, peek_image
from hypereyes.imagestore import ImageStore
from hypereyes_search import metrics
from hypereyes_search.api import (
    CacheControl,
    EntryError,
    EntryResult,
    ImageData,
    ImageEntry,
    SearchItem,
    SearchRequest,
    SearchResponse,
    TextEntry,
)
from hypereyes_search.backends import Backend, BackendError, ImageQuery
from hypereyes_search.cache import CachedResult, CacheMode, Kind, SearchCache, normalize_query
from hypereyes_search.recordings import Recordings, space
from hypereyes_search.settings import SearchSettings
from hypereyes_search.singleflight import SingleFlight

_tracer = trace.get_tracer(__name__)
log = logging.getLogger(__name__)


def _is_utf8(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


class InvalidEntry(ValueError):
    """A request the client must fix: HTTP 422, nothing searched, nothing stored."""

    def __init__(self, param: str, message: str) -> None:
        super().__init__(f"{param}: {message}")
        self.param = param
        self.message = message


RECORD_OVERHEAD = 64
"""A recorded result's bytes beyond its items' JSON: its timestamp, Redis's per-key cost."""


@dataclass(frozen=True)
class _Prepared:
    kind: Kind
    key: str
    text: str | None = None
    image: ImageQuery | None = None


class SearchService:
    def __init__(
        self,
        settings: SearchSettings,
        backend: Backend,
        cache: SearchCache,
        flights: SingleFlight,
        images: ImageStore,
        *,
        recordings: Recordings,
    ) -> None:
        self._settings = settings
        self._recordings = recordings
        self._backend = backend
        self._cache = cache
        self._flights = flights
        self._images = images

    async def search(self, request: SearchRequest) -> SearchResponse:
        limit = self._settings.SEARCH_MAX_BATCH
        if not request.entries:
            raise InvalidEntry("entries", "the batch is empty; send at least one entry")
        if len(request.entries) > limit:
            raise InvalidEntry(
                "entries", f"{len(request.entries)} entries; the limit is {limit} per request"
            )
        metrics.BATCH_ENTRIES.observe(len(request.entries))
        mode = self._cache.mode_for(request.cache)
        if request.cache is not None:
            metrics.EVAL_CACHE_ENTRIES.labels(mode).inc(len(request.entries))
        prepared = await self._prepare(request)
        looked_up = time.monotonic()
        cached = await self._cache.get_many([p.key for p in prepared])
        lookup_ms = round((time.monotonic() - looked_up) * 1000, 3)
        span = trace.get_current_span()
        span.set_attribute("search.entries", len(prepared))
        span.set_attribute("search.cache_hits", sum(c is not None for c in cached))
        # Hits are answered inline; only misses become concurrent tasks.
        results = [
            None if c is None else self._hit(p, c, lookup_ms)
            for p, c in zip(prepared, cached, strict=True)
        ]
        misses = [i for i, result in enumerate(results) if result is None]
        answered = await asyncio.gather(
            *(self._miss(prepared[i], request.top_k, mode, request.cache) for i in misses)
        )
        for i, result in zip(misses, answered, strict=True):
            results[i] = result
        return SearchResponse(results=[r for r in results if r is not None])

    async def _prepare(self, request: SearchRequest) -> list[_Prepared]:
        """Validate every entry (decoding images concurrently) before anything is searched."""
        cache = request.cache
        namespace = space(cache.owner, cache.namespace) if cache else None
        prepared: list[_Prepared | None] = []
        for index, entry in enumerate(request.entries):
            prepared.append(
                self._prepare_text(index, entry, request.top_k, namespace)
                if isinstance(entry, TextEntry)
                else None
            )
        images = [(i, e) for i, e in enumerate(request.entries) if isinstance(e, ImageEntry)]
        loaded = await asyncio.gather(*(self._load_image(i, e) for i, e in images))
        for (index, _), image in zip(images, loaded, strict=True):
            key = self._cache.key("image", image.sha256, request.top_k, namespace)
            prepared[index] = _Prepared("image", key, image=image)
        return [p for p in prepared if p is not None]

    def _prepare_text(
        self, index: int, entry: TextEntry, top_k: int, namespace: str | None
    ) -> _Prepared:
        text = normalize_query(entry.text)
        param = f"entries[{index}].text"
        if not text:
            raise InvalidEntry(param, "the query is blank")
        if not _is_utf8(text):
            raise InvalidEntry(param, "the query is not valid Unicode (a lone surrogate)")
        if len(text) > self._settings.SEARCH_MAX_QUERY_CHARS:
            raise InvalidEntry(
                param,
                f"the query has {len(text)} characters; "
                f"the limit is {self._settings.SEARCH_MAX_QUERY_CHARS}",
            )
        return _Prepared("text", self._cache.key("text", text, top_k, namespace), text=text)

    async def _load_image(self, index: int, entry: ImageEntry) -> ImageQuery:
        max_bytes = self._settings.SEARCH_MAX_IMAGE_BYTES
        if isinstance(entry.image, ImageData):
            param = f"entries[{index}].image.data"
            if len(entry.image.data) > max_bytes * 4 // 3 + 4:
                raise InvalidEntry(param, f"the image is over the limit of {max_bytes:,} bytes")
            try:
                data = base64.b64decode(entry.image.data, validate=True)
            except (binascii.Error, ValueError):
                raise InvalidEntry(param, "not valid base64 (standard alphabet)") from None
        else:
            param = f"entries[{index}].image.ref"
            stored = await self._images.get(entry.image.ref)
            if stored is None:
                raise InvalidEntry(
                    param,
                    "no image is stored under this sha256 (it may have expired); "
                    "send the image bytes as `data` instead",
                )
            data = stored
        try:
            return await asyncio.to_thread(self._decode, data)
        except ImageError as exc:
            raise InvalidEntry(param, str(exc)) from None

    def _decode(self, data: bytes) -> ImageQuery:
        header = peek_image(
            data,
            max_pixels=self._settings.SEARCH_MAX_IMAGE_PIXELS,
            max_bytes=self._settings.SEARCH_MAX_IMAGE_BYTES,
        )
        return ImageQuery.from_bytes(data, header)

    def _hit(self, entry: _Prepared, cached: CachedResult, lookup_ms: float) -> EntryResult:
        metrics.CACHE_HITS.labels(entry.kind).inc()
        metrics.REQUESTS.labels(self._backend.name, entry.kind, "ok").inc()
        return EntryResult(
            items=cached.items, cached=True, backend=self._backend.name, latency_ms=lookup_ms
        )

    async def _miss(
        self, entry: _Prepared, top_k: int, mode: CacheMode, cache: CacheControl | None
    ) -> EntryResult:
        started = time.monotonic()
        metrics.CACHE_MISSES.labels(entry.kind).inc()
        outcome = "ok"
        try:
            if mode == "replay":
                outcome = "cache_miss"
                return self._result(
                    started,
                    error=EntryError(
                        type="cache_miss",
                        message="replay mode: this search is not in the cache, "
                        "and replay never goes upstream",
                    ),
                )
            items, shared = await self._flights.run(
                entry.key, entry.kind, lambda: self._fetch(entry, top_k), keep=mode == "record"
            )
            if shared:
                metrics.SINGLEFLIGHT_SHARED.labels(entry.kind).inc()
            elif mode == "record" and cache is not None and cache.owner is not None:
                await self._recorded(cache.owner, cache.namespace, entry.key, items)
            return self._result(started, items=items, cached=shared)
        except BackendError as exc:
            outcome = exc.type
            return self._result(started, error=EntryError(type=exc.type, message=exc.message))
        except Exception:  # Redis down, a bug: this entry fails, the batch stands
            log.exception("search of a %s entry failed", entry.kind)
            outcome = "internal_error"
            message = "internal error searching this entry; the adapter's log has the details"
            return self._result(started, error=EntryError(type="internal_error", message=message))
        finally:
            metrics.REQUESTS.labels(self._backend.name, entry.kind, outcome).inc()

    async def _recorded(
        self, owner: str, namespace: str, key: str, items: list[SearchItem]
    ) -> None:
        """This caller recorded the result (it led the flight): the owner's to list, delete
        and be counted for; its size as stored, about."""
        nbytes = len(key) + sum(len(item.model_dump_json()) for item in items) + RECORD_OVERHEAD
        await self._recordings.add(owner, namespace, key, nbytes)

    async def _fetch(self, entry: _Prepared, top_k: int) -> list[SearchItem]:
        with _tracer.start_as_current_span(
            f"search {entry.kind}",
            attributes={"search.backend": self._backend.name, "search.kind": entry.kind},
        ):
            if entry.image is not None:
                return await self._backend.image(entry.image, top_k)
            assert entry.text is not None
            return await self._backend.text(entry.text, top_k)

    def _result(
        self,
        started: float,
        *,
        items: list[SearchItem] | None = None,
        cached: bool = False,
        error: EntryError | None = None,
    ) -> EntryResult:
        return EntryResult(
            items=items or [],
            cached=cached,
            backend=self._backend.name,
            latency_ms=round((time.monotonic() - started) * 1000, 3),
            error=error,
        )
