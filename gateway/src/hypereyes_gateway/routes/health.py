"""`/healthz` and `/health` (the process answers) and `/readyz` (it can serve: Redis
answers and a worker is alive), for probes."""

from typing import Literal

from fastapi import APIRouter
from pydantic import BaseModel
from redis.exceptions import RedisError

from hypereyes_gateway.deps import AppParts
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.openapi import errors

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Ready(BaseModel):
    status: Literal["ready"] = "ready"
    workers: int


@router.get("/healthz")
@router.get("/health")
async def healthz() -> Health:
    """The process answers (`/health` is vLLM's name for it, which OpenAI-compatible
    tools such as GuideLLM probe)."""
    return Health()


@router.get("/readyz", responses=errors(503))
async def readyz(app: AppParts) -> Ready:
    try:
        workers = await app.runs.workers()
    except RedisError as exc:
        raise ApiError(503, f"Redis is unreachable ({type(exc).__name__})") from None
    if not workers:
        raise ApiError(503, "no orchestrator worker is alive")
    return Ready(workers=len(workers))
