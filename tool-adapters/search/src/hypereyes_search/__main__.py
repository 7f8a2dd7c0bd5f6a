"""`python -m hypereyes_search [--host H] [--port P]`: run the search adapter, its public
listener (signed images only) on `SEARCH_PUBLIC_HOST`:`SEARCH_PUBLIC_PORT` beside."""

from fastapi import FastAPI

from hypereyes.service_token import ServiceTokenMissing
from hypereyes.serving import Listener, Service
from hypereyes_search.app import create_app
from hypereyes_search.backends.base import CorpusError
from hypereyes_search.settings import SearchSettings


def _public(settings: SearchSettings, app: FastAPI) -> list[Listener]:
    host = settings.SEARCH_PUBLIC_HOST or settings.HOST
    return [
        Listener(
            app.state.public_app,
            host,
            settings.SEARCH_PUBLIC_PORT,
            name="public",
            max_connections=settings.SEARCH_PUBLIC_MAX_CONNECTIONS,
        )
    ]


if __name__ == "__main__":
    Service(
        "hypereyes_search",
        SearchSettings,
        create_app,
        startup_errors=(CorpusError, ServiceTokenMissing),
        listeners=_public,
    ).serve()
