"""The search adapter's HTTP apps: the internal one (`POST /v1/search`, behind the service
token; health, metrics) and the public listener's (`hypereyes_search.public`)."""

import gc
import logging
import secrets
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any

from fastapi import APIRouter, FastAPI, Request, Response
from opentelemetry import trace
from redis.exceptions import RedisError

from hypereyes import docs, health
from hypereyes.body_limit import BodySizeLimit
from hypereyes.errors import ErrorResponse, error_response, install_error_handlers
from hypereyes.imagestore import ImageStore
from hypereyes.redis_client import RedisClient, create_redis
from hypereyes.service_token import ServiceAuth, ServiceTokenMissing
from hypereyes.telemetry import mount_metrics
from hypereyes_search import __version__, metrics
from hypereyes_search.api import SearchRequest, SearchResponse
from hypereyes_search.backends import Backend
from hypereyes_search.backends.serpapi import SerpApiBackend
from hypereyes_search.cache import SearchCache
from hypereyes_search.limiter import InflightLimiter
from hypereyes_search.public import create_public_app
from hypereyes_search.recordings import Recordings
from hypereyes_search.service import InvalidEntry, SearchService
from hypereyes_search.settings import SearchSettings
from hypereyes_search.signing import ImageURLSigner
from hypereyes_search.singleflight import SingleFlight

log = logging.getLogger("hypereyes_search")
_tracer = trace.get_tracer(__name__)


@dataclass
class _State:
    redis: RedisClient
    limiter: InflightLimiter
    backend: Backend
    images: ImageStore
    signer: ImageURLSigner
    service: SearchService


def _signer(settings: SearchSettings) -> ImageURLSigner:
    if settings.SEARCH_URL_SIGNING_KEY is not None:
        key = settings.SEARCH_URL_SIGNING_KEY.get_secret_value().encode()
    else:
        key = secrets.token_bytes(32)
        if settings.backend == "serpapi":
            log.warning(
                "SEARCH_URL_SIGNING_KEY is not set: image URLs are signed with a random key, "
                "valid only on this replica; set the same key on every replica"
            )
    if settings.backend == "serpapi" and settings.PUBLIC_BASE_URL is None:
        log.warning(
            "PUBLIC_BASE_URL is not set: SerpAPI fetches images from %s, which it can reach "
            "only if that address is public; image search fails otherwise",
            settings.public_base_url,
        )
    return ImageURLSigner(key, ttl_s=settings.SEARCH_IMAGE_URL_TTL_S)


def _build(settings: SearchSettings) -> _State:
    redis = create_redis(settings, name="hypereyes-search")
    limiter = InflightLimiter(
        redis,
        limit=settings.SEARCH_MAX_INFLIGHT,
        lease_ttl_s=settings.SEARCH_LEASE_TTL_S,
        max_waiters=settings.SEARCH_QUEUE_MAX,
    )
    images = ImageStore(redis, ttl_s=settings.SEARCH_IMAGE_TTL_S)
    signer = _signer(settings)

    async def publish(jpeg: bytes) -> str:
        sha = await images.put(jpeg)
        return f"{settings.public_base_url}/v1/images/{signer.sign(sha)}"

    backend: Backend
    if settings.backend == "serpapi":
        backend = SerpApiBackend(settings, limiter, publish)
    else:
        # Imported here: bm25s, numpy and the stemmer are the local corpus's alone (a
        # fifth of the adapter's start-up), not a SerpAPI deployment's.
        from hypereyes_search.backends.local import LocalBackend

        backend = LocalBackend(settings.SEARCH_CORPUS_DIR)
    cache = SearchCache(
        redis,
        backend=backend.name,
        backend_options=backend.cache_options(),
        mode=settings.SEARCH_CACHE_MODE,
        ttl_s={
            "text": settings.SEARCH_CACHE_TTL_TEXT_S,
            "image": settings.SEARCH_CACHE_TTL_IMAGE_S,
        },
    )
    flights = SingleFlight(cache, wait_s=settings.flight_wait_s)
    service = SearchService(settings, backend, cache, flights, images, recordings=Recordings(redis))
    return _State(redis, limiter, backend, images, signer, service)


router = APIRouter()
_ERRORS: dict[int | str, dict[str, Any]] = {code: {"model": ErrorResponse} for code in (413, 422)}


@router.post("/v1/search", response_model=SearchResponse, responses=_ERRORS)
async def search(request: Request, body: SearchRequest) -> Response:
    """Search every entry (text query or image) concurrently; one result per entry."""
    service: SearchService = request.app.state.search
    # FastAPI's own server span continues the caller's trace; this one is inside it.
    with _tracer.start_as_current_span("search.batch"):
        try:
            response = await service.search(body)
        except InvalidEntry as exc:
            metrics.BATCHES.labels("422").inc()
            return error_response(422, str(exc), param=exc.param)
        except RedisError as exc:  # the cache lookup itself failed: nothing can be served
            metrics.BATCHES.labels("503").inc()
            log.warning("batch refused: Redis unavailable (%s)", type(exc).__name__)
            return error_response(
                503,
                f"the adapter's Redis is unavailable ({type(exc).__name__}); retry later",
                headers={"Retry-After": "1"},
            )
        metrics.BATCHES.labels("200").inc()
        # Serialized here: FastAPI would validate the model once more on the way out.
        return Response(response.model_dump_json(), media_type="application/json")


def create_app(settings: SearchSettings) -> FastAPI:
    """The internal app; `app.state.public_app` is the public listener's, over the same
    state (serve it on `SEARCH_PUBLIC_PORT`). Raises ServiceTokenMissing without a token."""
    if settings.HYPEREYES_SERVICE_TOKEN is None:
        raise ServiceTokenMissing("search adapter")
    state = _build(settings)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        log.info(
            "search adapter %s: backend=%s cache=%s max_inflight=%d public=%s",
            __version__,
            state.backend.name,
            settings.SEARCH_CACHE_MODE,
            settings.SEARCH_MAX_INFLIGHT,
            settings.public_base_url,
        )
        # Objects from start-up (indexes, schemas) live forever: keep them out of GC scans.
        gc.freeze()
        yield
        await state.limiter.aclose()
        await state.backend.aclose()
        await state.redis.aclose()

    app = FastAPI(
        title="HyperEyes search adapter",
        version=__version__,
        summary="Batched text and image search: a global in-flight cap, a Redis cache.",
        lifespan=lifespan,
        # No redirect from a trailing slash: FastAPI's would name the request's Host.
        redirect_slashes=False,
        # Served by `docs.install`, from the service itself rather than a CDN.
        docs_url=None,
        redoc_url=None,
    )
    # Not FastAPI's `max_body_size`: its 413 is plain text ("Content Too Large") when
    # Content-Length is over, and says no limit; ours is the JSON error body with it.
    app.add_middleware(BodySizeLimit, max_bytes=settings.SEARCH_MAX_BODY_BYTES)
    tokens = settings.HYPEREYES_SERVICE_TOKEN.get_secret_value()
    app.add_middleware(ServiceAuth, tokens=tokens, service="search adapter")
    app.state.public_app = create_public_app(state.signer, state.images)
    install_error_handlers(app)
    mount_metrics(app)
    app.state.search = state.service
    app.include_router(router)
    health.install(app, _Probes(state))
    docs.install(app)
    return app


@dataclass(frozen=True)
class _Probes:
    state: _State

    def health(self) -> dict[str, Any]:
        return {}

    async def ready(self) -> dict[str, Any]:
        await health.redis_answers(self.state.redis.ping())
        return {"backend": self.state.backend.name}
