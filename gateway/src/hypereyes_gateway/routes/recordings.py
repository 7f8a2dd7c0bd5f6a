"""`/v1/recordings`: the evaluations' recorded searches of the caller's key: list them,
forget one (its results deleted, its bytes freed from the key's budget)."""

from typing import Annotated

from fastapi import APIRouter, Path
from pydantic import BaseModel

from hypereyes_gateway.deps import AppParts, KeyId
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.openapi import errors
from hypereyes_search.recordings import Recording

router = APIRouter(prefix="/v1/recordings", tags=["recordings"])
Namespace = Annotated[str, Path(pattern=r"^[A-Za-z0-9._-]{1,64}$", examples=["eval-demo"])]


class RecordingInfo(BaseModel):
    namespace: str
    searches: int
    """Results recorded."""
    bytes: int
    """What they take in the store: counted against the key's GATEWAY_MAX_KEY_STORED_MB."""

    @classmethod
    def of(cls, recording: Recording) -> "RecordingInfo":
        return cls(
            namespace=recording.namespace, searches=recording.searches, bytes=recording.bytes
        )


class RecordingList(BaseModel):
    recordings: list[RecordingInfo]


@router.get("", responses=errors(401))
async def recordings(app: AppParts, key_id: KeyId) -> RecordingList:
    """The namespaces this key recorded (`options.search_cache.mode: record`)."""
    found = await app.recordings.list(key_id)
    return RecordingList(recordings=[RecordingInfo.of(r) for r in found])


@router.delete("/{namespace}", responses=errors(401, 404, 422))
async def forget(app: AppParts, key_id: KeyId, namespace: Namespace) -> RecordingInfo:
    """Delete a recorded namespace of this key: its results, and their bytes from the
    key's budget; a later replay of it misses."""
    gone = await app.recordings.forget(key_id, namespace)
    if gone is None:
        raise ApiError(404, f"this key has no recorded namespace {namespace!r}", param="namespace")
    return RecordingInfo.of(gone)
