"""Configuration of the search adapter (environment variables)."""

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, model_validator

from hypereyes.settings import ServiceSettings
from hypereyes_search.api import MAX_ENTRIES

DEMO_CORPUS_DIR = Path(__file__).parent / "demo_corpus"

PositiveFloat = Annotated[float, Field(gt=0)]
PositiveInt = Annotated[int, Field(ge=1)]


class SearchSettings(ServiceSettings):
    PORT: Annotated[int, Field(ge=1, le=65535)] = 8090
    SEARCH_BACKEND: Literal["local", "serpapi"] | None = Field(
        None, description="`local` or `serpapi`; default: `serpapi` when a key is set."
    )
    SEARCH_CORPUS_DIR: Path = Field(
        DEMO_CORPUS_DIR, description="Corpus of the local backend (default: the demo corpus)."
    )
    SEARCH_MAX_INFLIGHT: PositiveInt = Field(
        64, description="Upstream requests in flight at once, across all replicas."
    )
    SEARCH_QUEUE_MAX: PositiveInt = Field(
        4096, description="Entries of one replica that may wait for an in-flight slot."
    )
    SEARCH_QUEUE_TIMEOUT_S: PositiveFloat = Field(
        30.0, description="Longest wait for an in-flight slot before `overloaded`."
    )
    SEARCH_LEASE_TTL_S: PositiveFloat = Field(
        10.0, description="Expiry of an in-flight lease that its replica stopped renewing."
    )
    SEARCH_CACHE_MODE: Literal["normal", "record", "replay"] = Field(
        "normal", description="`normal`, `record` (keep forever) or `replay` (cache only)."
    )
    SEARCH_CACHE_TTL_TEXT_S: PositiveInt = Field(86_400, description="TTL of text results.")
    SEARCH_CACHE_TTL_IMAGE_S: PositiveInt = Field(604_800, description="TTL of image results.")
    SEARCH_FLIGHT_LOCK_S: PositiveFloat | None = Field(
        None,
        description="Longest an identical miss waits on another replica's call "
        "(default: the longest one call can take, queue wait and retries included).",
    )
    SEARCH_MAX_BATCH: Annotated[int, Field(ge=1, le=MAX_ENTRIES)] = Field(
        32, description="Entries in one request."
    )
    SEARCH_MAX_QUERY_CHARS: PositiveInt = Field(1000, description="Length of a text query.")
    SEARCH_MAX_IMAGE_BYTES: PositiveInt = Field(10_000_000, description="Size of one image file.")
    SEARCH_MAX_IMAGE_PIXELS: PositiveInt = Field(
        40_000_000, description="Decoded pixels of one image (bomb guard)."
    )
    SEARCH_MAX_BODY_BYTES: PositiveInt = Field(64_000_000, description="Size of a request body.")
    SEARCH_IMAGE_TTL_S: PositiveInt = Field(
        3600, description="TTL of images stored at hx:img:{sha256}."
    )
    SEARCH_IMAGE_URL_TTL_S: PositiveInt = Field(900, description="Validity of a signed image URL.")
    SEARCH_URL_SIGNING_KEY: Annotated[SecretStr, Field(min_length=16)] | None = Field(
        None, description="HMAC key of image URLs (≥ 16 characters); the same on every replica."
    )
    SEARCH_PUBLIC_PORT: Annotated[int, Field(ge=1, le=65535)] = Field(
        8089,
        description="Port of the public listener: signed image links (`GET /v1/images/…`) "
        "and nothing else, for SerpAPI to fetch crops from.",
    )
    SEARCH_PUBLIC_HOST: str | None = Field(
        None, description="Interface of the public listener (default: HOST)."
    )
    SEARCH_PUBLIC_MAX_CONNECTIONS: Annotated[int, Field(ge=1)] = Field(
        256,
        description="Connections open at once on the public listener (HTTP_MAX_CONNECTIONS "
        "is the internal one's): a cap of its own, so that the internet's connections never "
        "take the descriptors the search API needs.",
    )
    PUBLIC_BASE_URL: str | None = Field(
        None,
        description="Base URL where SerpAPI reaches the public listener (default: its own "
        "address, reachable only where that is public).",
    )
    SERPAPI_API_KEY: Annotated[SecretStr, Field(min_length=1)] | None = Field(
        None, description="SerpAPI key."
    )
    SERPAPI_BASE_URL: str = Field("https://serpapi.com", description="SerpAPI base URL.")
    SERPAPI_IMAGE_ENGINE: Literal["google_lens", "google_reverse_image"] = Field(
        "google_lens", description="SerpAPI engine for image search."
    )
    SERPAPI_HL: str | None = Field(None, description="SerpAPI `hl` (interface language).")
    SERPAPI_GL: str | None = Field(None, description="SerpAPI `gl` (country).")
    SERPAPI_TIMEOUT_S: PositiveFloat = Field(20.0, description="Timeout of one SerpAPI call.")
    SERPAPI_MAX_RETRIES: Annotated[int, Field(ge=0, le=10)] = Field(
        3, description="Retries on 429, 5xx, timeouts and connection errors."
    )
    SERPAPI_BACKOFF_S: PositiveFloat = Field(
        0.5, description="First retry's backoff; doubles each time, with full jitter."
    )
    SERPAPI_BACKOFF_MAX_S: PositiveFloat = Field(10.0, description="Longest backoff.")
    SEARCH_BREAKER_FAILURES: PositiveInt = Field(
        5, description="Consecutive upstream failures that open the circuit breaker."
    )
    SEARCH_BREAKER_RESET_S: PositiveFloat = Field(
        30.0, description="How long the breaker stays open before calls are tried again."
    )

    @model_validator(mode="after")
    def _check_backend(self) -> "SearchSettings":
        if self.backend == "serpapi" and self.SERPAPI_API_KEY is None:
            raise ValueError("SEARCH_BACKEND=serpapi needs SERPAPI_API_KEY")
        if self.SEARCH_PUBLIC_PORT == self.PORT:
            raise ValueError("SEARCH_PUBLIC_PORT must differ from PORT (the internal listener)")
        return self

    @property
    def backend(self) -> Literal["local", "serpapi"]:
        if self.SEARCH_BACKEND is not None:
            return self.SEARCH_BACKEND
        return "serpapi" if self.SERPAPI_API_KEY is not None else "local"

    @property
    def flight_wait_s(self) -> float:
        """The longest one upstream search can take: queue wait, every attempt, every backoff."""
        if self.SEARCH_FLIGHT_LOCK_S is not None:
            return self.SEARCH_FLIGHT_LOCK_S
        attempts = self.SERPAPI_MAX_RETRIES + 1
        return (
            self.SEARCH_QUEUE_TIMEOUT_S
            + attempts * self.SERPAPI_TIMEOUT_S
            + self.SERPAPI_MAX_RETRIES * self.SERPAPI_BACKOFF_MAX_S
            + 5.0
        )

    @property
    def public_base_url(self) -> str:
        host = self.SEARCH_PUBLIC_HOST or self.HOST
        return (self.PUBLIC_BASE_URL or f"http://{host}:{self.SEARCH_PUBLIC_PORT}").rstrip("/")
