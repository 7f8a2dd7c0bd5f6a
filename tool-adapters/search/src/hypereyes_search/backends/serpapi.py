"""Google web search and reverse image search through SerpAPI.

Text: `engine=google`, items from `organic_results`. Images: `engine=google_lens` (items
from `visual_matches`) or `engine=google_reverse_image` (items from `image_results`);
SerpAPI fetches the image itself, from this adapter's signed `/v1/images/{token}` URL.

SerpAPI gives no relevance, but Google ranks by it, so the score is rank-based:
`max(0, 1 − 0.1 · (position − 1))` — 1.0, 0.9, 0.8, … for positions 1, 2, 3, …

Upstream HTTP is aiohttp rather than httpx: at 64 concurrent keep-alive connections httpx's
pool spends milliseconds of CPU per request (measured: 75 vs 576 requests/s against a
100 ms upstream on one core), and this path exists to keep 64 requests in flight.

Every attempt holds one in-flight slot of the global cap, and only while it is on the
wire: backoff between retries holds none. Retries (exponential backoff, full jitter,
`Retry-After` honoured) cover 429, 5xx, timeouts and connection errors only.
"""

import json
import time
from collections.abc import Awaitable, Callable
from typing import Any

import aiohttp
from opentelemetry import trace
from tenacity import (
    AsyncRetrying,
    RetryCallState,
    retry_if_exception,
    stop_after_attempt,
    wait_random_exponential,
)

from hypereyes.http_session import HttpSession
from hypereyes_search import metrics
from hypereyes_search.api import SearchItem
from hypereyes_search.backends.base import BackendError, ImageQuery
from hypereyes_search.breaker import CircuitBreaker, CircuitOpen
from hypereyes_search.cache import Kind
from hypereyes_search.limiter import InflightLimiter, Overloaded
from hypereyes_search.settings import SearchSettings

#: Stores a JPEG and returns a public URL for it.
ImagePublisher = Callable[[bytes], Awaitable[str]]

_NO_RESULTS = "hasn't returned any results"
_tracer = trace.get_tracer(__name__)


def rank_score(position: int) -> float:
    return round(max(0.0, 1.0 - 0.1 * (position - 1)), 4)


def _items(results: Any, top_k: int, content_keys: tuple[str, ...]) -> list[SearchItem]:
    if not isinstance(results, list):
        return []
    items = []
    for rank, result in enumerate(results, start=1):
        if not isinstance(result, dict) or not isinstance(result.get("link"), str):
            continue  # a malformed result is skipped, not fatal
        position = result.get("position")
        if not isinstance(position, int) or isinstance(position, bool) or position < 1:
            position = rank
        content = next((str(result[k]) for k in content_keys if result.get(k)), "")
        items.append(
            SearchItem(
                title=str(result.get("title") or ""),
                content=content,
                url=result["link"],
                score=rank_score(position),
            )
        )
        if len(items) == top_k:
            break
    return items


class SerpApiBackend:
    name = "serpapi"

    def __init__(
        self,
        settings: SearchSettings,
        limiter: InflightLimiter,
        publish: ImagePublisher,
    ) -> None:
        if settings.SERPAPI_API_KEY is None:
            raise ValueError("the serpapi backend needs SERPAPI_API_KEY")
        self._key = settings.SERPAPI_API_KEY.get_secret_value()
        self._settings = settings
        self._limiter = limiter
        self._publish = publish
        self._breaker = CircuitBreaker(
            self.name,
            failures=settings.SEARCH_BREAKER_FAILURES,
            reset_s=settings.SEARCH_BREAKER_RESET_S,
        )
        self._url = settings.SERPAPI_BASE_URL.rstrip("/") + "/search.json"
        self._http = HttpSession(
            limit=0, timeout=aiohttp.ClientTimeout(total=settings.SERPAPI_TIMEOUT_S)
        )
        self._locale = {
            k: v for k, v in (("hl", settings.SERPAPI_HL), ("gl", settings.SERPAPI_GL)) if v
        }

    def cache_options(self) -> dict[str, Any]:
        return {"image_engine": self._settings.SERPAPI_IMAGE_ENGINE, **self._locale}

    async def text(self, query: str, top_k: int) -> list[SearchItem]:
        data = await self._search("text", {"engine": "google", "q": query, **self._locale})
        return _items(data.get("organic_results"), top_k, ("snippet",))

    async def image(self, query: ImageQuery, top_k: int) -> list[SearchItem]:
        url = await self._publish(query.jpeg)
        engine = self._settings.SERPAPI_IMAGE_ENGINE
        if engine == "google_lens":
            data = await self._search("image", {"engine": engine, "url": url, **self._locale})
            return _items(data.get("visual_matches"), top_k, ("snippet", "source"))
        data = await self._search("image", {"engine": engine, "image_url": url, **self._locale})
        return _items(data.get("image_results"), top_k, ("snippet", "source"))

    async def _search(self, kind: Kind, params: dict[str, str]) -> dict[str, Any]:
        deadline = time.monotonic() + self._settings.SEARCH_QUEUE_TIMEOUT_S
        retrying = AsyncRetrying(
            stop=stop_after_attempt(self._settings.SERPAPI_MAX_RETRIES + 1),
            wait=self._backoff,
            retry=retry_if_exception(lambda e: isinstance(e, BackendError) and e.retryable),
            before_sleep=lambda _: metrics.UPSTREAM_RETRIES.labels(self.name, kind).inc(),
            reraise=True,
        )
        async for attempt in retrying:
            with attempt:
                return await self._attempt(kind, params, deadline)
        raise AssertionError("unreachable: tenacity reraises the last error")

    def _backoff(self, state: RetryCallState) -> float:
        error = state.outcome.exception() if state.outcome else None
        if isinstance(error, BackendError) and error.retry_after_s is not None:
            return min(error.retry_after_s, self._settings.SERPAPI_BACKOFF_MAX_S)
        jitter = wait_random_exponential(
            multiplier=self._settings.SERPAPI_BACKOFF_S, max=self._settings.SERPAPI_BACKOFF_MAX_S
        )
        return float(jitter(state))

    async def _attempt(self, kind: Kind, params: dict[str, str], deadline: float) -> dict[str, Any]:
        engine = params["engine"]
        try:
            self._breaker.before_call()  # fail fast, without queueing
            async with self._limiter.slot(max(0.0, deadline - time.monotonic())):
                self._breaker.before_call()  # it may have opened while this one queued
                with _tracer.start_as_current_span(
                    f"serpapi {engine}",
                    kind=trace.SpanKind.CLIENT,
                    attributes={
                        "search.backend": self.name,
                        "search.kind": kind,
                        "serpapi.engine": engine,
                    },
                ) as span:
                    started = time.monotonic()
                    outcome = "error"
                    try:
                        data = await self._request(params)
                        outcome = "ok"
                        return data
                    except BackendError as exc:
                        outcome = exc.type
                        span.set_status(trace.StatusCode.ERROR, exc.message)
                        raise
                    finally:
                        metrics.UPSTREAM_LATENCY.labels(self.name, kind, outcome).observe(
                            time.monotonic() - started
                        )
        except CircuitOpen as exc:
            raise BackendError("circuit_open", str(exc)) from None
        except Overloaded as exc:
            raise BackendError("overloaded", str(exc)) from None

    async def _request(self, params: dict[str, str]) -> dict[str, Any]:
        engine = params["engine"]
        try:
            async with self._http().get(self._url, params={**params, "api_key": self._key}) as r:
                status, retry_after, body = r.status, _retry_after(r), await r.read()
        except TimeoutError:
            self._breaker.record_failure()
            raise BackendError(
                "upstream_timeout",
                f"SerpAPI {engine} timed out after {self._settings.SERPAPI_TIMEOUT_S:g} s",
            ) from None
        except aiohttp.ClientError as exc:
            self._breaker.record_failure()
            raise BackendError(
                "upstream_unavailable", f"SerpAPI {engine} unreachable ({type(exc).__name__})"
            ) from None
        trace.get_current_span().set_attribute("http.response.status_code", status)
        data = _json_object(body)
        message = self._redact(str(data.get("error") or f"HTTP {status}"))
        if status == 429 or status >= 500:
            self._breaker.record_failure()
            raise BackendError(
                "upstream_unavailable",
                f"SerpAPI {engine} answered {status}: {message}",
                retry_after_s=retry_after,
            )
        self._breaker.record_success()
        if status != 200:
            raise BackendError("upstream_error", f"SerpAPI {engine} answered {status}: {message}")
        if not data:
            raise BackendError("upstream_error", f"SerpAPI {engine} answered 200 without JSON")
        if "error" in data and _NO_RESULTS not in message:
            raise BackendError("upstream_error", f"SerpAPI {engine}: {message}")
        return data

    def _redact(self, text: str) -> str:
        return text.replace(self._key, "[redacted]")

    async def aclose(self) -> None:
        await self._http.aclose()


def _json_object(body: bytes) -> dict[str, Any]:
    """The body as a JSON object, or {} when it is not one."""
    try:
        data = json.loads(body)
    except ValueError:
        return {}
    return data if isinstance(data, dict) else {}


def _retry_after(response: aiohttp.ClientResponse) -> float | None:
    value = response.headers.get("Retry-After", "")
    try:
        return max(0.0, float(value))
    except ValueError:
        return None
