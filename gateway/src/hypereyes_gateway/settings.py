"""Configuration of the gateway (environment variables)."""

from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator

from hypereyes_orchestrator.settings import RunStoreSettings

Positive = Annotated[int, Field(ge=1)]


class GatewaySettings(RunStoreSettings):
    PORT: Annotated[int, Field(ge=1, le=65535)] = 8080
    GATEWAY_WORKERS: Annotated[int, Field(ge=1, le=64)] = Field(
        1,
        description="Processes serving the gateway's port (uvicorn's workers; the kernel "
        "spreads connections over them): one per core the gateway may use. Every limit is "
        "kept in Redis, so they hold across processes as across replicas.",
    )
    REDIS_MAX_CONNECTIONS: Annotated[int, Field(ge=2)] = Field(
        16,
        description="Connections in the gateway's Redis pool: every client it serves shares "
        "them (one follows all their runs' events; the rest serve short commands).",
    )
    HYPEREYES_API_KEYS: str = Field(
        "", description="Comma-separated sha256 hex digests of the accepted API keys."
    )
    HYPEREYES_API_KEYS_FILE: Path | None = Field(
        None, description="A file of key digests, one per line (`#` comments); added to the above."
    )
    GATEWAY_MODEL: str = Field(
        "hypereyes", description="The model id of /v1/models and chat completions."
    )
    GATEWAY_MAX_BODY_BYTES: Positive = Field(20_000_000, description="Size of a request body.")
    GATEWAY_MAX_JSON_OBJECTS: Positive = Field(
        4096,
        description="Objects and arrays in a JSON body, counted before it is parsed (a "
        "parse of many small values holds the process: 413 past it).",
    )
    GATEWAY_MAX_JSON_VALUES: Positive = Field(
        65_536,
        description="Values in a JSON body (its commas), counted before it is parsed (413 "
        "past it).",
    )
    GATEWAY_MAX_IMAGES: Annotated[int, Field(ge=0, le=50)] = Field(
        8, description="Images in one request."
    )
    GATEWAY_MAX_IMAGE_BYTES: Positive = Field(10_000_000, description="Size of one image.")
    GATEWAY_MAX_IMAGE_PIXELS: Positive = Field(
        40_000_000, description="Decoded pixels of one image (bomb guard)."
    )
    GATEWAY_MAX_REQUEST_PIXELS: Positive = Field(
        80_000_000,
        description="Decoded pixels of a run's images together: a request's and its "
        "session's (read from their headers, before any is decoded).",
    )
    GATEWAY_MAX_KEY_PIXELS: Positive = Field(
        320_000_000,
        description="Decoded pixels of one API key's runs in flight together (queued or "
        "running, all gateway replicas together).",
    )
    GATEWAY_MAX_KEY_STORED_MB: Annotated[int, Field(ge=0)] = Field(
        1024,
        description="Megabytes one API key may keep in Redis (its runs' images and records "
        "until they expire, its recorded searches until deleted; all replicas together); "
        "0: no bound.",
    )
    GATEWAY_MAX_QUESTION_CHARS: Positive = Field(4000, description="Length of a question.")
    GATEWAY_MAX_CONTEXT_CHARS: Positive = Field(
        16_000,
        description="Length of the earlier exchanges a question carries as context (a chat's "
        "earlier messages, a session's earlier questions and answers), as the policy reads them.",
    )
    GATEWAY_RATE_LIMIT_RPM: Positive = Field(
        60, description="Requests per minute per API key (all gateway replicas together)."
    )
    GATEWAY_IMAGE_READS_PER_MIN: Positive = Field(
        120,
        description="Reads of a run's images (`/v1/runs/{id}/images/…`: inputs and crops) "
        "per minute per API key, a minute's worth at once (a run viewer loads up to about "
        "50); all gateway replicas together.",
    )
    GATEWAY_MAX_CONCURRENT_RUNS: Positive = Field(
        8, description="Runs of one API key queued or running at once."
    )
    GATEWAY_MAX_BACKLOG: Positive = Field(
        1000, description="Runs waiting for a worker beyond which new runs are refused (429)."
    )
    GATEWAY_URL_ALLOWLIST: str = Field(
        "",
        description="Comma-separated networks (CIDR) and host names image URLs may point to "
        "even though they are not public (internal image hosts).",
    )
    GATEWAY_FETCH_TIMEOUT_S: Annotated[float, Field(gt=0)] = Field(
        10.0, description="Time to fetch one image URL, redirects and body included."
    )
    GATEWAY_FETCH_MAX_REDIRECTS: Annotated[int, Field(ge=0, le=10)] = Field(
        3, description="Redirects followed when fetching an image URL."
    )
    GATEWAY_SEARCH_RECORDING: bool = Field(
        True,
        description="Whether `/v1/ask` may record an evaluation's searches "
        "(`options.search_cache.mode: record`, kept with no TTL); replaying is always allowed.",
    )
    GATEWAY_SESSION_TTL_S: Annotated[int, Field(ge=60)] = Field(
        3600, description="How long a session (its images and Q&A) is kept after its last use."
    )
    GATEWAY_PUBLIC_BASE_URL: str | None = Field(
        None,
        description="The gateway's address as its clients reach it (`https://hx.example.com`, "
        "a path prefix allowed): the base of the URLs it answers with (a response's "
        "`input_items` images). Unset: those URLs are relative (`/v1/runs/…`), to be "
        "resolved against the address the client called. Never the request's `Host`.",
    )

    @field_validator("GATEWAY_PUBLIC_BASE_URL")
    @classmethod
    def _check_public_base_url(cls, value: str | None) -> str | None:
        if not value:
            return None
        scheme, sep, rest = value.partition("://")
        if scheme not in ("http", "https") or not sep or not rest or rest[0] in "/?#":
            raise ValueError("GATEWAY_PUBLIC_BASE_URL is an http(s):// URL with a host")
        if "?" in rest or "#" in rest:
            raise ValueError("GATEWAY_PUBLIC_BASE_URL has no query or fragment")
        return value.rstrip("/")

    def public_url(self, path: str) -> str:
        """`path` (`/v1/…`) as clients reach it: under GATEWAY_PUBLIC_BASE_URL, else as is."""
        base = self.GATEWAY_PUBLIC_BASE_URL
        return f"{base}{path}" if base else path

    def allowlist(self) -> list[str]:
        return [entry.strip() for entry in self.GATEWAY_URL_ALLOWLIST.split(",") if entry.strip()]
