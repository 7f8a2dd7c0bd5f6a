"""The adapter's wire format: request and response models of `POST /v1/search`."""

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag

#: A hard ceiling, checked while parsing; the configured limit is SEARCH_MAX_BATCH.
MAX_ENTRIES = 1024

Sha256 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$", description="sha256 hex digest")]

ErrorType = Literal[
    "overloaded",
    "cache_miss",
    "circuit_open",
    "upstream_timeout",
    "upstream_unavailable",
    "upstream_error",
    "internal_error",
]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ImageData(_Strict):
    data: str = Field(description="The image file's bytes, base64 (standard alphabet).")


class ImageRef(_Strict):
    ref: Sha256 = Field(description="sha256 of image bytes already stored at hx:img:{sha256}.")


class TextEntry(_Strict):
    text: str = Field(description="A text query.")


def _tag_by_key(*keys: str) -> Any:
    """Tell union members apart by which key an object has, for clear error messages."""

    def tag(value: Any) -> str | None:
        found = (
            value.keys() if isinstance(value, dict) else getattr(type(value), "model_fields", {})
        )
        return next((k for k in keys if k in found), None)

    return tag


class ImageEntry(_Strict):
    image: Annotated[
        Annotated[ImageData, Tag("data")] | Annotated[ImageRef, Tag("ref")],
        Discriminator(
            _tag_by_key("data", "ref"),
            custom_error_type="invalid_image",
            custom_error_message='an image is {"data": "<base64>"} or {"ref": "<sha256>"}',
        ),
    ]


Entry = Annotated[
    Annotated[TextEntry, Tag("text")] | Annotated[ImageEntry, Tag("image")],
    Discriminator(
        _tag_by_key("text", "image"),
        custom_error_type="invalid_entry",
        custom_error_message='an entry is {"text": "..."} or {"image": {...}}',
    ),
]


class CacheControl(_Strict):
    """An evaluation's own cache: its results kept apart, under `namespace`, with no TTL.

    `record` reads the namespace and stores every upstream result there for good;
    `replay` reads it and never goes upstream (a search it lacks fails as `cache_miss`)."""

    mode: Literal["record", "replay"]
    namespace: Annotated[str, Field(pattern=r"^[A-Za-z0-9._-]{1,64}$")] = Field(
        description="Letters, digits, `.`, `_`, `-`; one per benchmark, say."
    )
    owner: Annotated[str | None, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")] = Field(
        default=None,
        description="Whose namespace it is: the gateway sets the caller's key id here "
        "(whatever a client sent), so a key records and replays its own namespaces only; "
        "its recorded bytes count against that key.",
    )


class SearchRequest(_Strict):
    entries: list[Entry] = Field(
        max_length=MAX_ENTRIES,
        description="Text queries and images, searched concurrently (SEARCH_MAX_BATCH, "
        f"at most {MAX_ENTRIES}).",
    )
    top_k: Annotated[int, Field(ge=1, le=10)] = 3
    cache: CacheControl | None = Field(
        default=None,
        description="Record into or replay from an evaluation's cache; the shared cache "
        "when absent. An adapter in replay mode (SEARCH_CACHE_MODE) replays either way.",
    )


class SearchItem(BaseModel):
    title: str
    content: str
    url: str
    score: Annotated[float, Field(ge=0.0, le=1.0)] = Field(
        description="Relevance in [0, 1]; how each backend derives it is in the README."
    )


class EntryError(BaseModel):
    type: ErrorType
    message: str


class EntryResult(BaseModel):
    items: list[SearchItem] = Field(default_factory=list)
    cached: bool = False
    backend: str
    latency_ms: float
    error: EntryError | None = None


class SearchResponse(BaseModel):
    results: list[EntryResult]
