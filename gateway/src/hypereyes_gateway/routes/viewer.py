"""`/`: the run viewer, a static page of the gateway's own (`viewer/`) that asks with an
image and draws the run's events as they come. No build step and nothing from outside:
three files and an icon, served under a Content-Security-Policy that allows only this origin's
scripts and styles (no inline script, no `style` attribute), and images from this origin
or the page's own blobs (the crops, fetched with the key)."""

from importlib import resources

from fastapi import APIRouter, Response

from hypereyes_gateway.deps import AppParts
from hypereyes_gateway.errors import ApiError

router = APIRouter(include_in_schema=False)

CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob:; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
HEADERS = {
    "Content-Security-Policy": CSP,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}
_MEDIA_TYPES = {
    "index.html": "text/html; charset=utf-8",
    "viewer.js": "text/javascript; charset=utf-8",
    "viewer.css": "text/css; charset=utf-8",
    "favicon.svg": "image/svg+xml",
}
_FILES = {
    name: (resources.files("hypereyes_gateway") / "viewer" / name).read_bytes()
    for name in _MEDIA_TYPES
}


@router.get("/")
async def page(app: AppParts) -> Response:
    """The page, told this gateway's limit on a question's length (it counts as you type)."""
    limit = str(app.settings.GATEWAY_MAX_QUESTION_CHARS).encode()
    body = _FILES["index.html"].replace(b"{{max_question_chars}}", limit)
    return Response(body, media_type=_MEDIA_TYPES["index.html"], headers=HEADERS)


@router.get("/favicon.ico")
async def favicon() -> Response:
    """The icon browsers ask for at the root, whatever page they are on (an SVG: every
    browser that asks takes one)."""
    return _file("favicon.svg")


@router.get("/viewer/{name}")
async def asset(name: str) -> Response:
    if name == "index.html" or name not in _FILES:
        raise ApiError(404, f"the viewer has no file {name[:80]!r}")
    return _file(name)


def _file(name: str) -> Response:
    return Response(_FILES[name], media_type=_MEDIA_TYPES[name], headers=HEADERS)
