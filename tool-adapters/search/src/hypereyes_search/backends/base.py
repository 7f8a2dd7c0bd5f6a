"""What a search backend is: text and image search returning scored items."""

import functools
import sys
from dataclasses import dataclass, field
from typing import Any, Protocol

from PIL import Image

from hypereyes.images import (
    SEARCH_THUMBNAIL_SIDE,
    ImageHeader,
    check_jpeg,
    content_hash,
    decode_image,
    encode_jpeg,
    search_thumbnail_image,
)
from hypereyes_search.api import ErrorType, SearchItem


class CorpusError(ValueError):
    """The local backend's corpus can't be read: a service that starts on it stops, saying
    why."""


class BackendError(Exception):
    """A search that failed; `type` is the entry's error type, `message` safe to show."""

    def __init__(self, type: ErrorType, message: str, *, retry_after_s: float | None = None):
        super().__init__(message)
        self.type: ErrorType = type
        self.message = message
        self.retry_after_s = retry_after_s

    @property
    def retryable(self) -> bool:
        return self.type in ("upstream_timeout", "upstream_unavailable")


@dataclass(frozen=True)
class ImageQuery:
    """An image to search, reduced to what backends need: the bytes that go upstream, and
    its thumbnail, decoded when a backend first looks at it (the local index does; SerpAPI
    only sends the bytes). A batch of large images stays small: each full-size decode is
    dropped once it is thumbnailed."""

    sha256: str
    """Of the image bytes as received: the cache key."""
    jpeg: bytes = field(repr=False)
    """What goes upstream: the thumbnail as JPEG q95, as PROTOCOL.md prescribes."""
    source: bytes = field(repr=False)
    """The bytes as received."""

    @functools.cached_property
    def thumbnail(self) -> Image.Image:
        """RGB, long side at most 1024 px. CPU-heavy: read it in a worker thread."""
        # Its size was checked against the adapter's limit when the query was made.
        return search_thumbnail_image(decode_image(self.source, max_pixels=sys.maxsize).image)

    @classmethod
    def from_bytes(cls, data: bytes, header: ImageHeader) -> "ImageQuery":
        """CPU-heavy (decode, resize, encode): call it in a worker thread. ImageError for
        an image that does not decode.

        A JPEG already within 1024 px (the orchestrator sends exactly that) goes upstream
        as received, checked but not decoded, nor encoded a second time."""
        sha256 = content_hash(data)
        if header.format == "JPEG" and max(header.width, header.height) <= SEARCH_THUMBNAIL_SIDE:
            check_jpeg(data)
            return cls(sha256=sha256, jpeg=data, source=data)
        thumbnail = search_thumbnail_image(decode_image(data, max_pixels=sys.maxsize).image)
        query = cls(sha256=sha256, jpeg=encode_jpeg(thumbnail), source=data)
        query.__dict__["thumbnail"] = thumbnail  # decoded already: cached_property's slot
        return query


class Backend(Protocol):
    name: str

    def cache_options(self) -> dict[str, Any]:
        """Everything besides the query that changes results: part of the cache key."""
        ...

    async def text(self, query: str, top_k: int) -> list[SearchItem]: ...

    async def image(self, query: ImageQuery, top_k: int) -> list[SearchItem]: ...

    async def aclose(self) -> None: ...
