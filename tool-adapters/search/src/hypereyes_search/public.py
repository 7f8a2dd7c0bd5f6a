"""The adapter's public listener: `GET /v1/images/{token}` and nothing else.

SerpAPI's image engines fetch each crop by URL, so this listener must be reachable from
the internet (`PUBLIC_BASE_URL` points at it). It answers a valid, unexpired signed
image, and 404 to everything else — every other path and method, no docs, no metrics —
so exposing it exposes no search, no cache and no SerpAPI key. The internal listener
(`/v1/search`, health, metrics) stays inside the deployment.
"""

from fastapi import APIRouter, FastAPI, Request, Response
from fastapi.responses import JSONResponse
from opentelemetry import trace
from redis.exceptions import RedisError
from starlette.exceptions import HTTPException

from hypereyes.errors import error_response
from hypereyes.imagestore import ImageStore
from hypereyes_search import metrics
from hypereyes_search.signing import ImageURLSigner, InvalidToken

_tracer = trace.get_tracer(__name__)
GONE = "no such image: the link is invalid or has expired"


def create_public_app(signer: ImageURLSigner, images: ImageStore) -> FastAPI:
    """The public listener's app, over the internal app's signer and image store."""
    # No redirect from a trailing slash (`/v1/images/x/`): a 404 like everything else.
    app = FastAPI(docs_url=None, redoc_url=None, openapi_url=None, redirect_slashes=False)
    app.state.signer, app.state.images = signer, images
    app.exception_handler(HTTPException)(_not_here)
    app.include_router(router)
    return app


router = APIRouter()


async def _not_here(_: Request, exc: Exception) -> JSONResponse:
    # A 405 (another method on an image's path) says a route is there: 404 like any.
    metrics.PUBLIC_REQUESTS.labels("not_found").inc()
    return error_response(404, "not found: this address serves signed image links only")


@router.api_route("/v1/images/{token}", methods=["GET", "HEAD"])
async def image(request: Request, token: str) -> Response:
    with _tracer.start_as_current_span("image.fetch") as span:
        outcome, response = await _image(request.app.state.signer, request.app.state.images, token)
        span.set_attribute("hypereyes.outcome", outcome)
        metrics.PUBLIC_REQUESTS.labels(outcome).inc()
        return response


async def _image(signer: ImageURLSigner, images: ImageStore, token: str) -> tuple[str, Response]:
    try:
        sha = signer.verify(token)
    except InvalidToken:
        return "invalid", error_response(404, GONE)
    try:
        data = await images.get(sha)
    except RedisError as exc:  # found by the campaign: a 500 while Redis restarted
        return "unavailable", error_response(
            503,
            f"the adapter's Redis is unavailable ({type(exc).__name__}); retry later",
            headers={"Retry-After": "1"},
        )
    if data is None:
        return "expired", error_response(404, GONE)
    headers = {"Cache-Control": "private"}
    return "served", Response(data, media_type=_media_type(data), headers=headers)


def _media_type(data: bytes) -> str:
    if data.startswith(b"\xff\xd8"):
        return "image/jpeg"
    if data.startswith(b"\x89PNG"):
        return "image/png"
    return "application/octet-stream"
