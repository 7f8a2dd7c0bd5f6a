"""Local stand-in for SerpAPI (https://serpapi.com/search.json) used by tests and benchmarks.

Speaks the JSON shapes of the ``google``, ``google_lens`` and ``google_reverse_image`` engines,
trimmed to the fields that matter, and adds control endpoints for latency and failure injection:

    python -m uvicorn serpapi:app --app-dir tests/fakes --host 127.0.0.1 --port 8765
    python tests/fakes/serpapi.py --port 8765

State is module-level and in-process, so run a single worker. Every counter update happens
without an ``await`` in between, so it is consistent under asyncio concurrency.
"""

from __future__ import annotations

import argparse
import asyncio
import copy
import hashlib
import os
import random
import re
import ssl
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from http import HTTPStatus
from typing import Any, ClassVar
from urllib.parse import quote, urlencode

import httpx
import uvicorn
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse
from starlette.routing import Route

JSON = dict[str, Any]

FETCH_TIMEOUT_S = 5.0
HISTORY_LIMIT = 2000
RESULTS_PER_PAGE = 5
INVALID_KEY_ERROR = (
    "Invalid API key. Your API key should be here: https://serpapi.com/manage-api-key"
)
NO_RESULTS_ERROR = "Google hasn't returned any results for this query."
IMAGE_ERROR = "Couldn't get image. Please make sure the url is correct and publicly accessible."
SEP = " \u203a "  # Google's breadcrumb separator in displayed_link
# engine -> the query parameter it requires
ENGINE_PARAM = {"google": "q", "google_lens": "url", "google_reverse_image": "image_url"}

DEFAULT_CONFIG: JSON = {
    "latency_ms": 0.0,
    "jitter_ms": 0.0,
    # engine -> {"latency_ms", "jitter_ms"}: that engine's own, in place of the two above
    "engine_latency": {},
    # the share of searches answered with fail_status (a real API's small error rate)
    "error_rate": 0.0,
    "fail_next": 0,
    "fail_status": 500,
    # when not empty, each injected failure's status is drawn from these instead
    "fail_statuses": [],
    # the share of searches that hang for hang_ms before answering: a caller's timeout
    "hang_rate": 0.0,
    "hang_ms": 0.0,
    "retry_after": None,
    "fail_substrings": [],
}

_SSL_CONTEXT = ssl.create_default_context()  # built once: creating one per fetch is slow


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _is_count(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _is_latency(value: object) -> bool:
    if not isinstance(value, dict) or set(value) - {"latency_ms", "jitter_ms"}:
        return False
    return all(_is_number(v) and v >= 0 for v in value.values())


_CONFIG_CHECKS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "latency_ms": (lambda v: _is_number(v) and v >= 0, "a non-negative number"),
    "jitter_ms": (lambda v: _is_number(v) and v >= 0, "a non-negative number"),
    "engine_latency": (
        lambda v: (
            isinstance(v, dict)
            and set(v) <= set(ENGINE_PARAM)
            and all(_is_latency(x) for x in v.values())
        ),
        "a map of engines to {latency_ms, jitter_ms}, each a non-negative number",
    ),
    "error_rate": (lambda v: _is_number(v) and 0 <= v <= 1, "a number from 0 to 1"),
    "fail_next": (_is_count, "a non-negative integer"),
    "fail_status": (lambda v: _is_count(v) and 400 <= v <= 599, "an HTTP error status (400-599)"),
    "fail_statuses": (
        lambda v: isinstance(v, list) and all(_is_count(x) and 400 <= x <= 599 for x in v),
        "a list of HTTP error statuses (400-599)",
    ),
    "hang_rate": (lambda v: _is_number(v) and 0 <= v <= 1, "a number from 0 to 1"),
    "hang_ms": (lambda v: _is_number(v) and v >= 0, "a non-negative number"),
    "retry_after": (lambda v: v is None or (_is_number(v) and v >= 0), "a number >= 0 or null"),
    "fail_substrings": (
        lambda v: isinstance(v, list) and all(isinstance(s, str) and s for s in v),
        "a list of non-empty strings",
    ),
}


def _validate_config(patch: JSON) -> str | None:
    """Return an error message for a bad config patch, else None."""
    unknown = sorted(set(patch) - set(DEFAULT_CONFIG))
    if unknown:
        return f"Unknown config key(s): {', '.join(unknown)}"
    for key, value in patch.items():
        check, expected = _CONFIG_CHECKS[key]
        if not check(value):
            return f"`{key}` must be {expected}"
    return None


@dataclass
class Stats:
    requests: int = 0
    by_engine: Counter[str] = field(default_factory=Counter)
    inflight: int = 0
    peak_inflight: int = 0
    at_peak: list[JSON] = field(default_factory=list)
    """The searches in flight when the peak was last reached: engine, seconds since each
    began, what it was doing, whether its caller had hung up (for a peak past a cap)."""
    queries: deque[str] = field(default_factory=lambda: deque(maxlen=HISTORY_LIMIT))
    failures: int = 0
    fetched_sha256: deque[str] = field(default_factory=lambda: deque(maxlen=HISTORY_LIMIT))

    def reset(self) -> None:
        """Zero everything. ``inflight`` is a live gauge: it survives and seeds the new peak."""
        self.requests = self.failures = 0
        self.by_engine.clear()
        self.queries.clear()
        self.fetched_sha256.clear()
        self.peak_inflight = self.inflight
        self.at_peak = []

    def as_json(self) -> JSON:
        return {
            "requests": self.requests,
            "by_engine": dict(self.by_engine),
            "inflight": self.inflight,
            "peak_inflight": self.peak_inflight,
            "at_peak": self.at_peak,
            "queries": list(self.queries),
            "failures": self.failures,
            "fetched_sha256": list(self.fetched_sha256),
        }


CONFIG: JSON = copy.deepcopy(DEFAULT_CONFIG)
STATS = Stats()


def reset_state() -> None:
    """The defaults and zeroed stats; searches still in flight stay counted until they end."""
    CONFIG.clear()
    CONFIG.update(copy.deepcopy(DEFAULT_CONFIG))
    STATS.reset()


# --------------------------------------------------------------------------- helpers


def _digest(*parts: str) -> str:
    return hashlib.sha256("\x1f".join(parts).encode()).hexdigest()


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "query"


def _utc(ts: float) -> str:
    return datetime.fromtimestamp(ts, UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _metadata(search_id: str, started: float, url_key: str, url: str, *, ok: bool = True) -> JSON:
    base = f"https://serpapi.com/searches/{search_id[:16]}/{search_id}"
    now = time.time()
    return {
        "id": search_id,
        "status": "Success" if ok else "Error",
        "json_endpoint": f"{base}.json",
        "created_at": _utc(started),
        "processed_at": _utc(now),
        url_key: url,
        "raw_html_file": f"{base}.html",
        "total_time_taken": round(now - started, 2),
    }


def _error(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status, headers=headers)


def _failure_message(status: int) -> str:
    if status == 429:
        return "Your account has run out of searches."
    if status == 401:
        return INVALID_KEY_ERROR
    if status == 403:
        return "The account associated with this API key doesn't have permission to do this."
    if status == 500:
        return "Internal Server Error"
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Internal Server Error" if status >= 500 else "Bad Request"


def _injected_failure() -> JSONResponse:
    status = int(random.choice(CONFIG["fail_statuses"] or [CONFIG["fail_status"]]))
    headers = None
    if CONFIG["retry_after"] is not None:
        headers = {"Retry-After": f"{float(CONFIG['retry_after']):g}"}
    STATS.failures += 1
    return _error(status, _failure_message(status), headers)


def _should_fail(value: str) -> bool:
    """Decide (synchronously, so atomically) whether this request gets an injected failure."""
    if CONFIG["fail_next"] > 0:
        CONFIG["fail_next"] -= 1
        return True
    if any(sub in value for sub in CONFIG["fail_substrings"]):
        return True
    return random.random() < float(CONFIG["error_rate"])


def _delay_ms(engine: str) -> float:
    latency = CONFIG["engine_latency"].get(engine) or CONFIG
    hang = float(CONFIG["hang_ms"]) if random.random() < float(CONFIG["hang_rate"]) else 0.0
    return (
        hang
        + float(latency.get("latency_ms", 0))
        + random.uniform(0, float(latency.get("jitter_ms", 0)))
    )


class _Flight:
    """One search in flight, from its start until its answer or its caller hanging up."""

    open: ClassVar[set[_Flight]] = set()

    def __init__(self, request: Request) -> None:
        # A caller that timed out, hung up and at once sent its next search is one search
        # in flight, not two: a hang-up read in the same batch of I/O as this request is
        # known to the server already (its connection is closing), though the task that
        # would count it out has not run yet. Those are counted out first, with no await.
        for flight in list(_Flight.open):
            if flight._disconnected():
                flight.end()
        self._cycle = getattr(request.receive, "__self__", None)
        self.engine = request.query_params.get("engine") or "google"
        self.began = time.monotonic()
        self.doing = "answering"
        _Flight.open.add(self)
        STATS.inflight += 1
        if STATS.inflight >= STATS.peak_inflight:
            STATS.peak_inflight = STATS.inflight
            STATS.at_peak = [flight.describe() for flight in _Flight.open]

    def describe(self) -> JSON:
        return {
            "engine": self.engine,
            "age_s": round(time.monotonic() - self.began, 3),
            "doing": self.doing,
            "caller_gone": self._disconnected(),
        }

    def _disconnected(self) -> bool:
        """The caller hung up, as far as the server has read (uvicorn's request cycle:
        its transport closes as the hang-up is read, `disconnected` is set a turn later)."""
        transport = getattr(self._cycle, "transport", None)
        closing = transport is not None and transport.is_closing()
        return closing or bool(getattr(self._cycle, "disconnected", False))

    def end(self) -> None:
        if self in _Flight.open:
            _Flight.open.discard(self)
            STATS.inflight -= 1


async def _wait_unless_gone(request: Request, seconds: float, flight: _Flight) -> bool:
    """Sleep, unless the client hangs up first (a caller's timeout): False then, and the
    search stops counting as in flight at once, as a server's does when its client is
    gone."""

    async def gone() -> None:
        while (await request.receive())["type"] != "http.disconnect":
            pass
        flight.end()

    waiting = asyncio.ensure_future(asyncio.sleep(seconds))
    watching = asyncio.ensure_future(gone())
    done, _ = await asyncio.wait({waiting, watching}, return_when=asyncio.FIRST_COMPLETED)
    waiting.cancel()
    watching.cancel()
    return waiting in done


async def _fetch_image(url: str) -> bytes | None:
    """Download the image like SerpAPI does; None when it is unreachable, non-200 or empty."""
    try:
        async with httpx.AsyncClient(
            timeout=FETCH_TIMEOUT_S, follow_redirects=True, verify=_SSL_CONTEXT, trust_env=False
        ) as client:
            resp = await client.get(url)
    except (httpx.HTTPError, httpx.InvalidURL, ValueError):
        return None
    if resp.status_code != 200 or not resp.content:
        return None
    return resp.content


# --------------------------------------------------------------------------- engines


def _google(params: dict[str, str], started: float) -> JSON:
    q = params["q"]
    hl, gl = params.get("hl", "en"), params.get("gl", "us")
    num = params.get("num", "")
    search_id = _digest("google", q, hl, gl, num)[:24]
    google_query: dict[str, str] = {"q": q, "oq": q, "hl": hl, "gl": gl}
    if num:
        google_query["num"] = num
    google_url = "https://www.google.com/search?" + urlencode(
        {**google_query, "sourceid": "chrome", "ie": "UTF-8"}
    )
    search_parameters = {
        "engine": "google",
        "q": q,
        "google_domain": "google.com",
        "hl": hl,
        "gl": gl,
        **({"num": num} if num else {}),
        "device": "desktop",
    }
    body: JSON = {
        "search_metadata": _metadata(search_id, started, "google_url", google_url),
        "search_parameters": search_parameters,
    }
    if "noresults" in q:
        body["search_information"] = {
            "organic_results_state": "Fully empty",
            "query_displayed": q,
        }
        body["error"] = NO_RESULTS_ERROR
        return body

    seed = int(search_id, 16)
    try:
        count = max(1, min(RESULTS_PER_PAGE, int(num)))
    except ValueError:
        count = RESULTS_PER_PAGE
    slug = _slug(q)
    titles = [
        f"{q} - Overview",
        f"{q}: A Complete Guide",
        f"What is {q}? Explained",
        f"{q} - Latest News and Updates",
        f"{q} - Frequently Asked Questions",
    ]
    results = []
    for pos in range(1, count + 1):
        link = f"https://example.org/{slug}/{pos}"
        ved = _digest(search_id, str(pos))[:20]
        results.append(
            {
                "position": pos,
                "title": titles[pos - 1],
                "link": link,
                "redirect_link": (
                    "https://www.google.com/url?sa=t&source=web&rct=j&url="
                    f"{quote(link, safe='')}&ved={ved}"
                ),
                "displayed_link": f"https://example.org{SEP}{slug}{SEP}{pos}",
                "snippet": (
                    f"Result {pos} about {q}. Everything you need to know about {q}, "
                    "collected from reliable sources and kept up to date."
                ),
                "snippet_highlighted_words": [q],
                "source": "Example.org",
            }
        )
    body["search_information"] = {
        "organic_results_state": "Results for exact spelling",
        "query_displayed": q,
        "total_results": 10_000 + seed % 9_000_000,
        "time_taken_displayed": round(0.2 + (seed % 40) / 100, 2),
    }
    body["organic_results"] = results
    return body


def _image_error(engine: str, params: dict[str, str], started: float, url_key: str) -> JSON:
    image = params[ENGINE_PARAM[engine]]
    search_id = _digest(engine, image, "error")[:24]
    return {
        "search_metadata": _metadata(
            search_id, started, url_key, _engine_url(engine, image), ok=False
        ),
        "search_parameters": {"engine": engine, ENGINE_PARAM[engine]: image},
        "error": IMAGE_ERROR,
    }


def _engine_url(engine: str, image: str) -> str:
    if engine == "google_lens":
        return "https://lens.google.com/uploadbyurl?" + urlencode({"url": image})
    return "https://www.google.com/searchbyimage?" + urlencode({"image_url": image, "safe": "off"})


def _google_lens(params: dict[str, str], started: float, data: bytes) -> JSON:
    url = params["url"]
    sha12 = hashlib.sha256(data).hexdigest()[:12]
    search_id = _digest("google_lens", url, sha12)[:24]
    matches = []
    for pos in range(1, RESULTS_PER_PAGE + 1):
        tbn = _digest(sha12, str(pos))[:32]
        matches.append(
            {
                "position": pos,
                "title": f"Visual match {pos} for image {sha12}",
                "link": f"https://example.org/lens/{sha12}/{pos}",
                "source": "Example.org",
                "source_icon": "https://encrypted-tbn0.gstatic.com/faviconV2?url=https://example.org",
                "thumbnail": f"https://encrypted-tbn0.gstatic.com/images?q=tbn:{tbn}",
                "thumbnail_width": 225,
                "thumbnail_height": 225,
                "image": f"https://example.org/images/{sha12}/{pos}.jpg",
                "image_width": 1024,
                "image_height": 1024,
            }
        )
    return {
        "search_metadata": _metadata(
            search_id, started, "google_lens_url", _engine_url("google_lens", url)
        ),
        "search_parameters": {
            "engine": "google_lens",
            "url": url,
            "hl": params.get("hl", "en"),
            "country": params.get("gl", "us"),
        },
        "visual_matches": matches,
    }


def _google_reverse_image(params: dict[str, str], started: float, data: bytes) -> JSON:
    image_url = params["image_url"]
    sha12 = hashlib.sha256(data).hexdigest()[:12]
    search_id = _digest("google_reverse_image", image_url, sha12)[:24]
    seed = int(search_id, 16)
    results = [
        {
            "position": pos,
            "title": f"Page {pos} showing image {sha12}",
            "link": f"https://example.org/reverse/{sha12}/{pos}",
            "displayed_link": f"https://example.org{SEP}reverse{SEP}{sha12}{SEP}{pos}",
            "snippet": f"Page {pos} that contains a copy of image {sha12}.",
            "source": "Example.org",
        }
        for pos in range(1, RESULTS_PER_PAGE + 1)
    ]
    return {
        "search_metadata": _metadata(
            search_id,
            started,
            "google_reverse_image_url",
            _engine_url("google_reverse_image", image_url),
        ),
        "search_parameters": {
            "engine": "google_reverse_image",
            "image_url": image_url,
            "google_domain": "google.com",
            "hl": params.get("hl", "en"),
            "gl": params.get("gl", "us"),
            "device": "desktop",
        },
        "search_information": {
            "query_displayed": f"image {sha12}",
            "total_results": 1_000 + seed % 900_000,
            "time_taken_displayed": round(0.2 + (seed % 40) / 100, 2),
        },
        "knowledge_graph": {
            "title": f"Image {sha12}",
            "description": f"Entity recognised in image {sha12}.",
        },
        "image_results": results,
    }


# --------------------------------------------------------------------------- routes


async def search(request: Request) -> JSONResponse:
    started = time.time()
    params = dict(request.query_params)
    engine = params.get("engine") or "google"  # SerpAPI defaults to google
    param = ENGINE_PARAM.get(engine)
    value = params.get(param, "") if param else ""

    # All accounting and decisions happen before the first await (atomic under asyncio).
    flight = _Flight(request)
    STATS.requests += 1
    STATS.by_engine[engine] += 1
    if value:
        STATS.queries.append(value)
    try:
        early: JSONResponse | None = None
        if params.get("api_key") != os.environ.get("FAKE_SERPAPI_KEY", "test-key"):
            early = _error(401, INVALID_KEY_ERROR)
        elif param is None:
            early = _error(400, f"Unsupported `{engine}` search engine.")
        elif not value:
            early = _error(400, f"Missing query `{param}` parameter.")
        elif _should_fail(value):
            early = _injected_failure()

        delay_ms = _delay_ms(engine)
        flight.doing = "waiting (latency)"
        if delay_ms > 0 and not await _wait_unless_gone(request, delay_ms / 1000, flight):
            return _error(499, "the client went away")  # nobody reads it
        if early is not None:
            return early

        if engine == "google":
            return JSONResponse(_google(params, started))
        url_key = "google_lens_url" if engine == "google_lens" else "google_reverse_image_url"
        flight.doing = "fetching the image"
        data = await _fetch_image(value)
        if data is None:
            return JSONResponse(_image_error(engine, params, started, url_key))
        STATS.fetched_sha256.append(hashlib.sha256(data).hexdigest())
        if engine == "google_lens":
            return JSONResponse(_google_lens(params, started, data))
        return JSONResponse(_google_reverse_image(params, started, data))
    finally:
        flight.end()


async def control_config(request: Request) -> JSONResponse:
    try:
        patch = await request.json()
    except ValueError:
        return _error(400, "Body must be a JSON object.")
    if not isinstance(patch, dict):
        return _error(400, "Body must be a JSON object.")
    problem = _validate_config(patch)
    if problem:
        return _error(400, problem)
    CONFIG.update(patch)
    return JSONResponse(CONFIG)


async def control_stats(request: Request) -> JSONResponse:
    return JSONResponse(STATS.as_json())


async def control_reset(request: Request) -> JSONResponse:
    reset_state()
    return JSONResponse({"status": "ok", "config": CONFIG})


async def healthz(request: Request) -> JSONResponse:
    return JSONResponse({"status": "ok"})


app = Starlette(
    routes=[
        Route("/search.json", search, methods=["GET"]),
        Route("/search", search, methods=["GET"]),
        Route("/_control/config", control_config, methods=["POST"]),
        Route("/_control/stats", control_stats, methods=["GET"]),
        Route("/_control/reset", control_reset, methods=["POST"]),
        Route("/healthz", healthz, methods=["GET"]),
    ]
)


def main() -> None:
    parser = argparse.ArgumentParser(description="Fake SerpAPI server")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument("--log-level", default="warning")
    parser.add_argument("--access-log", action="store_true")
    # Longer than uvicorn's 5 s default, so pooled client connections are not dropped mid-run.
    parser.add_argument("--timeout-keep-alive", type=int, default=75)
    args = parser.parse_args()
    uvicorn.run(
        app,
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        access_log=args.access_log,
        timeout_keep_alive=args.timeout_keep_alive,
        backlog=4096,
    )


if __name__ == "__main__":
    main()
