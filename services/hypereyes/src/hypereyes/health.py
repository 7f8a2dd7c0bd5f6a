"""The probes every service answers, one router for all: `/healthz` (and `/health`,
vLLM's name for it, which OpenAI-compatible tools such as GuideLLM probe): the process
answers; `/readyz`: it can serve now. Each service says what they report with a `Probes`
it gives `install`."""

from collections.abc import Awaitable
from typing import Any, Literal, Protocol, TypeVar

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict
from redis.exceptions import RedisError

from hypereyes.errors import ErrorResponse, error_response


class Health(BaseModel):
    """The process answers; what else it says is the service's own."""

    model_config = ConfigDict(extra="allow")
    status: Literal["ok"] = "ok"


class Ready(BaseModel):
    """It can serve; what else it says (its workers, its backend) is the service's own."""

    model_config = ConfigDict(extra="allow")
    status: Literal["ready"] = "ready"


class NotReady(Exception):
    """Why a service can't serve now: its `/readyz` answers 503 saying so."""


T = TypeVar("T")


async def redis_answers(call: Awaitable[T]) -> T:
    """A Redis call a service needs to serve: its answer, else NotReady saying so."""
    try:
        return await call
    except RedisError as exc:
        raise NotReady(f"Redis is unreachable ({type(exc).__name__})") from None


class Probes(Protocol):
    def health(self) -> dict[str, Any]:
        """What `/healthz` reports beside its status: nothing slow, nothing remote."""
        ...

    async def ready(self) -> dict[str, Any]:
        """What `/readyz` reports beside its status; raises NotReady when it can't serve."""
        ...


router = APIRouter(tags=["health"])


def install(app: FastAPI, probes: Probes) -> None:
    app.state.probes = probes
    app.include_router(router)


def _probes(request: Request) -> Probes:
    probes: Probes = request.app.state.probes
    return probes


@router.get("/healthz")
@router.get("/health")
async def healthz(request: Request) -> Health:
    """The process answers."""
    return Health(**_probes(request).health())


@router.get("/readyz", responses={503: {"model": ErrorResponse}}, response_model=Ready)
async def readyz(request: Request) -> Ready | JSONResponse:
    """The service can serve now; 503 saying why not."""
    try:
        details = await _probes(request).ready()
    except NotReady as exc:
        return error_response(503, str(exc))
    return Ready(**details)
