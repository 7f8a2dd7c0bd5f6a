"""What the routes depend on: the caller's API key, and the app's parts, which `create_app`
keeps in `app.state` (one set per app, so tests can build several)."""

import time
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.applications import Starlette

from hypereyes.redis_client import RedisClient
from hypereyes_gateway.auth import KeyRing
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.fetch import ImageFetcher
from hypereyes_gateway.gateway import Gateway
from hypereyes_gateway.settings import GatewaySettings
from hypereyes_orchestrator.client import OrchestratorClient
from hypereyes_search.recordings import Recordings


@dataclass(frozen=True)
class Parts:
    settings: GatewaySettings
    redis: RedisClient
    keys: KeyRing
    fetcher: ImageFetcher
    gateway: Gateway
    runs: OrchestratorClient
    recordings: Recordings
    started: int = field(default_factory=lambda: int(time.time()))
    """When the app was built: the `created` of the model it serves."""


def parts_of(app: Starlette) -> Parts:
    found = app.state.parts
    assert isinstance(found, Parts), "create_app keeps the app's Parts in app.state.parts"
    return found


async def _parts(request: Request) -> Parts:
    return parts_of(request.app)


# Dependencies are `async def`: FastAPI runs a plain `def` one in a worker thread, three
# thread hops a request for what takes microseconds.
AppParts = Annotated[Parts, Depends(_parts)]


async def gateway(app: AppParts) -> Gateway:
    return app.gateway


GatewayDep = Annotated[Gateway, Depends(gateway)]

# auto_error=False: a missing or malformed credential gets the gateway's own 401 (in the
# OpenAI shape on the OpenAI paths), not FastAPI's.
bearer = HTTPBearer(auto_error=False, description="An API key: `Authorization: Bearer <key>`.")


async def api_key(
    app: AppParts, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
) -> str:
    """The id of the caller's key; a 401 when there is no valid one."""
    key_id = app.keys.identify(credentials.credentials) if credentials else None
    if key_id is None:
        raise ApiError(
            401,
            "a valid API key is required: send `Authorization: Bearer <key>`",
            headers={"WWW-Authenticate": "Bearer"},
            reason="auth",
        )
    return key_id


KeyId = Annotated[str, Depends(api_key)]
