"""Each service's API reference, `/docs` (Swagger UI) and `/redoc`, whose scripts, styles
and icon the service serves itself (the copies `fastapi-offline` ships): the pages work
with no network and load nothing from another host, where FastAPI's own load from a CDN."""

from importlib.resources import files

from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

ASSETS = "/docs-assets"
router = APIRouter(include_in_schema=False)


def install(app: FastAPI) -> None:
    """On an app made with `docs_url=None, redoc_url=None` (FastAPI's, from a CDN, off)."""
    folder = files("fastapi_offline").joinpath("static")
    app.mount(ASSETS, StaticFiles(directory=str(folder)), name="docs-assets")
    app.include_router(router)


def _at(request: Request) -> tuple[str, str]:
    """Where the document and the assets are, behind whatever prefix serves the app."""
    root = request.scope.get("root_path", "")
    return f"{root}{request.app.openapi_url}", f"{root}{ASSETS}"


@router.get("/docs")
async def swagger_ui(request: Request) -> HTMLResponse:
    document, assets = _at(request)
    return get_swagger_ui_html(
        openapi_url=document,
        title=f"{request.app.title} — API",
        swagger_js_url=f"{assets}/swagger-ui-bundle.js",
        swagger_css_url=f"{assets}/swagger-ui.css",
        swagger_favicon_url=f"{assets}/favicon.png",
    )


@router.get("/redoc")
async def redoc(request: Request) -> HTMLResponse:
    document, assets = _at(request)
    return get_redoc_html(
        openapi_url=document,
        title=f"{request.app.title} — API",
        redoc_js_url=f"{assets}/redoc.standalone.js",
        redoc_favicon_url=f"{assets}/favicon.png",
        with_google_fonts=False,
    )
