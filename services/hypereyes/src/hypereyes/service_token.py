"""Service-to-service authentication: every internal API (the search adapter's
`/v1/search`, policy-sim) requires `Authorization: Bearer <HYPEREYES_SERVICE_TOKEN>`.

Inside a deployment any pod can reach any other: a NetworkPolicy narrows who, the token
says it is one of ours. Health and metrics stay open (probes and Prometheus carry no
token); they are served on internal listeners only. The setting holds one token, or
during a rotation several, comma-separated: the first is sent, every one accepted
(docs/security.md#rotating-the-service-token).
"""

import hmac
import os
import re

from prometheus_client import Counter
from starlette.types import ASGIApp, Receive, Scope, Send

from hypereyes.errors import error_response

ENV = "HYPEREYES_SERVICE_TOKEN"
MIN_CHARS = 16
OPEN_PATHS = frozenset({"/healthz", "/readyz", "/health", "/metrics"})
"""What a probe or Prometheus reads, without a token."""
_TOKEN = re.compile(r"^[!-~]+$")  # printable ASCII, no spaces: what a header carries

REFUSED = Counter(
    "hypereyes_service_auth_refused_total",
    "Requests to an internal API refused for a missing or wrong service token.",
    ["reason"],
)


class ServiceTokenMissing(ValueError):
    """A service with an internal API started without a token."""

    def __init__(self, service: str) -> None:
        super().__init__(
            f"{ENV} is not set: the {service} refuses to serve its API to anyone who can "
            "reach it; set the same random token (e.g. `openssl rand -hex 32`) on every "
            "service of the deployment"
        )


def check_tokens(value: str) -> list[str]:
    """The tokens of a setting, or ValueError saying what is wrong (never echoing one)."""
    tokens = [token.strip() for token in value.split(",")]
    for number, token in enumerate(tokens, 1):
        if len(token) < MIN_CHARS or not _TOKEN.match(token):
            raise ValueError(
                f"service token {number} is not usable: at least {MIN_CHARS} printable "
                "characters, no spaces (several are separated by commas)"
            )
    return tokens


def outgoing(setting: str | None = None) -> str | None:
    """The token a client sends: the first of `setting`, else of the environment's."""
    value = setting if setting is not None else os.environ.get(ENV)
    return check_tokens(value)[0] if value else None


def bearer(token: str | None) -> dict[str, str]:
    """The header that carries `token` (none without one)."""
    return {"Authorization": f"Bearer {token}"} if token else {}


class ServiceAuth:
    """ASGI middleware: every path but `OPEN_PATHS` needs one of `tokens` as a bearer
    credential (compared in constant time, each one); else a 401 that says which."""

    def __init__(self, app: ASGIApp, *, tokens: str, service: str) -> None:
        self._app = app
        self._tokens = [token.encode() for token in check_tokens(tokens)]
        self._service = service

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in OPEN_PATHS:
            await self._app(scope, receive, send)
            return
        presented = _credential(scope)
        if presented is not None and self._accepts(presented):
            await self._app(scope, receive, send)
            return
        reason = "missing" if presented is None else "wrong"
        REFUSED.labels(reason).inc()
        what = "no service token" if presented is None else "a service token that is not valid"
        response = error_response(
            401,
            f"the {self._service}'s API is internal and this request carries {what}: send "
            f"`Authorization: Bearer` with the deployment's {ENV}",
            headers={"WWW-Authenticate": "Bearer"},
        )
        await response(scope, receive, send)

    def _accepts(self, presented: bytes) -> bool:
        found = False
        for token in self._tokens:  # every one compared: no early exit to time
            found |= hmac.compare_digest(presented, token)
        return found


def _credential(scope: Scope) -> bytes | None:
    name: bytes
    value: bytes
    for name, value in scope["headers"]:
        if name == b"authorization":
            scheme, _, credential = value.partition(b" ")
            if scheme.lower() == b"bearer" and credential.strip():
                return credential.strip()
            return b""  # present but not a bearer token: wrong, not missing
    return None
