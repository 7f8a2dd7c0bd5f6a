"""API keys: `Authorization: Bearer <key>`, checked against configured sha256 digests.

The gateway never holds a key, only its digest. A request's key is hashed and compared
with every configured digest in constant time; the first 16 hex digits of the digest are
the key's id, which owns the runs and sessions it creates.
"""

import hashlib
import hmac
import re
from pathlib import Path

DIGEST = re.compile(r"^[0-9a-f]{64}$")


class KeyConfigError(ValueError):
    """The configured keys are unusable; the message says which entry and why."""


def digest(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def key_id(key: str) -> str:
    """The id of a key: what owns its runs, sessions, budgets and recordings."""
    return _id_of(digest(key))


def _id_of(key_digest: str) -> str:
    return key_digest[:16]


class KeyRing:
    def __init__(self, digests: set[str]) -> None:
        if not digests:
            raise KeyConfigError(
                "no API keys are configured: set HYPEREYES_API_KEYS (sha256 hex digests, "
                'e.g. `printf %s "$KEY" | sha256sum`) or HYPEREYES_API_KEYS_FILE'
            )
        self._digests = sorted(digests)

    @classmethod
    def load(cls, inline: str, path: Path | None) -> "KeyRing":
        entries = [(f"HYPEREYES_API_KEYS entry {n}", e) for n, e in enumerate(inline.split(","), 1)]
        if path is not None:
            try:
                lines = path.read_text(encoding="utf-8").splitlines()
            except OSError as exc:
                raise KeyConfigError(f"HYPEREYES_API_KEYS_FILE can't be read: {exc}") from None
            entries += [
                (f"{path.name} line {n}", line.split("#")[0]) for n, line in enumerate(lines, 1)
            ]
        digests = set()
        for where, entry in entries:
            value = entry.strip().lower()
            if not value:
                continue
            if not DIGEST.match(value):
                raise KeyConfigError(f"{where} is not a sha256 hex digest (64 hex digits)")
            digests.add(value)
        return cls(digests)

    def identify(self, token: str) -> str | None:
        """The key id of `token` (a `Bearer` credential) if it is a valid key, else None."""
        candidate = digest(token)
        found = None
        for known in self._digests:  # every digest is compared: no early exit to time
            if hmac.compare_digest(candidate, known):
                found = known
        return _id_of(found) if found else None
