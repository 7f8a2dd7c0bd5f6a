"""Sessions: a follow-up question reuses the session's images and earlier Q&A.

`hx:session:{id}` (JSON): the owning key, the images' sha256 (in the shared image store)
and each earlier question with its run's id; the answers are read from the runs when a
follow-up comes, so a client that went away before its answer loses nothing. The TTL
restarts with every use. A session belongs to the key that made it: any other key is
told it doesn't exist.
"""

import re
import secrets

from pydantic import BaseModel, Field, ValidationError
from redis.asyncio import Redis

KEY = "hx:session:"
SESSION_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
MAX_HISTORY = 10
"""Exchanges kept: the oldest go first, so a long session's prompt stays bounded."""


class Session(BaseModel):
    id: str
    owner: str
    images: list[str] = Field(default_factory=list)
    runs: list[tuple[str, str]] = Field(default_factory=list)
    """(question, run id), oldest first."""


class Sessions:
    def __init__(self, redis: "Redis", *, ttl_s: int) -> None:
        self._redis = redis
        self._ttl_s = ttl_s

    async def get(self, session_id: str, owner: str) -> Session | None:
        if not SESSION_ID.match(session_id):
            return None
        raw = await self._redis.get(KEY + session_id)
        if raw is None:
            return None
        try:
            session = Session.model_validate_json(raw)
        except ValidationError:
            return None
        return session if session.owner == owner else None

    def new(self, owner: str) -> Session:
        return Session(id=f"sess_{secrets.token_hex(12)}", owner=owner)

    async def save(self, session: Session) -> None:
        session.runs = session.runs[-MAX_HISTORY:]
        await self._redis.set(KEY + session.id, session.model_dump_json(), ex=self._ttl_s)
