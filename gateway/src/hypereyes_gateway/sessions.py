"""Sessions: a follow-up question reuses the session's images and earlier Q&A.

`hx:session:{id}` (JSON): the owning key, the images' sha256 (in the shared image store)
and each earlier question with its run's id; the answers are read from the runs when a
follow-up comes, so a client that went away before its answer loses nothing. The TTL
restarts with every use. A session belongs to the key that made it: any other key is
told it doesn't exist.

One question at a time: a follow-up needs the answer before it, so one asked while the
session's last question still runs is refused (409), and a session is saved only if no
other request saved it since it was read (its `version`, compared in one script), so two
follow-ups racing can't overwrite each other: one of them is refused instead.
"""

import re
import secrets

from pydantic import BaseModel, Field, ValidationError

from hypereyes.redis_client import RedisClient

KEY = "hx:session:"
SESSION_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
MAX_HISTORY = 10
"""Exchanges kept: the oldest go first, so a long session's prompt stays bounded."""

# KEYS: session. ARGV: the version read, the new JSON, TTL s. → 1 saved, 0 changed meanwhile
_SAVE = """
local current = redis.call('GET', KEYS[1])
local version = 0
if current then version = cjson.decode(current)['version'] or 0 end
if version ~= tonumber(ARGV[1]) then return 0 end
redis.call('SET', KEYS[1], ARGV[2], 'EX', ARGV[3])
return 1
"""


class Session(BaseModel):
    id: str
    owner: str
    version: int = 0
    """Saves so far: a save expects the one it read."""
    images: list[str] = Field(default_factory=list)
    runs: list[tuple[str, str]] = Field(default_factory=list)
    """(question, run id), oldest first."""


class Sessions:
    def __init__(self, redis: RedisClient, *, ttl_s: int) -> None:
        self._redis = redis
        self._ttl_s = ttl_s
        self._save = redis.register_script(_SAVE)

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

    async def save(self, session: Session) -> bool:
        """Store `session` unless it changed since it was read; False when it had."""
        read = session.version
        saved = session.model_copy(
            update={"runs": session.runs[-MAX_HISTORY:], "version": read + 1}
        )
        stored = await self._save(
            keys=[KEY + session.id], args=[read, saved.model_dump_json(), self._ttl_s]
        )
        if not stored:
            return False
        session.runs, session.version = saved.runs, saved.version
        return True
