"""What every listener bounds of its connections: how long a request may take to arrive,
and how many connections may be open at once.

uvicorn times only the wait between requests (its keep-alive timer, armed once a response
is sent): a connection that sends nothing, half a head, or a head and half a body is held
until the client lets go, and each holds a file descriptor of the process. Here, per
connection:

- a request's head (request line and headers) arrives whole within `header_timeout_s`
  of the connection's opening, or of the first byte of a next request;
- while its body arrives, no silence lasts `body_timeout_s`: between pieces, not for
  the whole body, so a slow but steady upload goes through;
- past either, the client is answered 408 where no response has begun, and the
  connection is closed (`hypereyes_http_connections_closed_total{reason}`).

A wait that is the server's, not the client's, does not count: reading paused because
the app has not yet taken what came, an `Expect: 100-continue` body the app has not yet
asked for, a next request's head behind a response still being made.

Per listener, at most `max_connections` are open (`hypereyes_http_connections_open`):
one more is answered 503 and closed as it is accepted. A flood then holds at most the
cap and the accept queue (`backlog`) in descriptors; `fit_descriptors` makes sure the
process may open that many for every listener, and what else it needs besides.
"""

import asyncio
import functools
import resource
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from prometheus_client import Counter, Gauge
from uvicorn.config import Config
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
from uvicorn.server import ServerState

MAX_BACKLOG = 2048
"""The accept queue of a listener whose cap is larger (uvicorn's default)."""

RESERVED_FDS = 1024
"""Descriptors a process needs beside its listeners' connections: its Redis pool, its
outgoing HTTP clients, its files, the interpreter's own."""

CLOSED = Counter(
    "hypereyes_http_connections_closed_total",
    "Connections the server closed: a request's head or body not received in time, or one "
    "more connection than the listener's cap.",
    ["listener", "reason"],
)
OPEN = Gauge(
    "hypereyes_http_connections_open",
    "Connections open, by listener.",
    ["listener"],
    multiprocess_mode="livesum",  # the service's, however many processes it runs as
)


def _response(status: bytes, message: bytes, *extra: bytes) -> bytes:
    return b"".join(
        [
            b"HTTP/1.1 " + status + b"\r\n",
            b"content-type: text/plain; charset=utf-8\r\n",
            b"content-length: " + str(len(message)).encode() + b"\r\n",
            *(header + b"\r\n" for header in extra),
            b"connection: close\r\n\r\n",
            message,
        ]
    )


TIMED_OUT = _response(b"408 Request Timeout", b"the request was not received in time")
OVER_CAPACITY = _response(b"503 Service Unavailable", b"too many connections", b"retry-after: 1")


@dataclass(frozen=True)
class ConnectionLimits:
    """One listener's bounds (`listener` names it in the metrics)."""

    listener: str
    max_connections: int
    header_timeout_s: float
    body_timeout_s: float

    @property
    def backlog(self) -> int:
        """The listener's accept queue: what may be accepted in one burst, before the
        connections over the cap are closed."""
        return min(self.max_connections, MAX_BACKLOG)

    @property
    def descriptors(self) -> int:
        """The most descriptors the listener's connections hold at once."""
        return self.max_connections + self.backlog

    def protocol(self) -> Callable[..., asyncio.Protocol]:
        """What uvicorn's `http` option takes: a factory of connections bound by these
        limits (a partial of a module-level class, so that a worker process unpickles it)."""
        return functools.partial(LimitedHttp, limits=self)


class DescriptorsShort(Exception):
    """The process may not open as many descriptors as its listeners' caps need."""


def fit_descriptors(listeners: Sequence[ConnectionLimits]) -> None:
    """Raise this process's soft RLIMIT_NOFILE to what `listeners` and `RESERVED_FDS`
    need, where it is lower (its children, uvicorn's workers, inherit it). Raises
    `DescriptorsShort` when the hard limit is lower still."""
    needed = sum(limits.descriptors for limits in listeners) + RESERVED_FDS
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft >= needed:
        return
    if hard != resource.RLIM_INFINITY and hard < needed:
        caps = ", ".join(f"{limits.listener} {limits.max_connections}" for limits in listeners)
        raise DescriptorsShort(
            f"the connection caps ({caps}; each with an accept queue of as many, up to "
            f"{MAX_BACKLOG}) and {RESERVED_FDS} more need {needed} file descriptors, and this "
            f"process may open {hard} (RLIMIT_NOFILE): lower HTTP_MAX_CONNECTIONS (or a "
            "listener's own cap), or raise the limit (ulimit -n, docker run --ulimit "
            "nofile=…, systemd's LimitNOFILE)"
        )
    resource.setrlimit(resource.RLIMIT_NOFILE, (needed, hard))


class LimitedHttp(HttpToolsProtocol):
    """uvicorn's httptools connection, bound by a listener's `ConnectionLimits`.

    One timer per connection, armed while the server waits on the client for a head
    (`_waiting_for == "head"`) or for the rest of a body (`"body"`); none while the app
    works or between requests (uvicorn's keep-alive timer is armed then)."""

    def __init__(
        self,
        config: Config,
        server_state: ServerState,
        app_state: dict[str, Any],
        _loop: asyncio.AbstractEventLoop | None = None,
        *,
        limits: ConnectionLimits,
    ) -> None:
        super().__init__(config, server_state, app_state, _loop)
        self.limits = limits
        self._admitted = False
        self._waiting_for: Literal["head", "body"] | None = None
        self._since = 0.0
        """When the wait began: the head's first byte, the body's latest piece."""
        self._timer: asyncio.TimerHandle | None = None

    def connection_made(  # type: ignore[override]
        self, transport: asyncio.Transport
    ) -> None:
        if len(self.connections) >= self.limits.max_connections:
            CLOSED.labels(self.limits.listener, "over_capacity").inc()
            transport.write(OVER_CAPACITY)
            transport.close()
            return
        super().connection_made(transport)
        self._admitted = True
        OPEN.labels(self.limits.listener).inc()
        self._wait_for("head")

    def connection_lost(self, exc: Exception | None) -> None:
        if not self._admitted:
            return
        self._admitted = False
        self._stop_waiting()
        OPEN.labels(self.limits.listener).dec()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if not self._admitted:
            return
        if self._waiting_for is None:
            self._wait_for("head")  # a next request's first bytes (or bytes that begin none)
        super().data_received(data)

    # httptools' callbacks, from within `data_received`
    def on_message_begin(self) -> None:
        super().on_message_begin()
        if self._waiting_for is None:
            self._wait_for("head")  # a next request in the same read as the last one's end

    def on_headers_complete(self) -> None:
        super().on_headers_complete()
        self._wait_for("body")  # a request without one is complete at once: no wait

    def on_body(self, body: bytes) -> None:
        super().on_body(body)
        self._since = self.loop.time()

    def on_message_complete(self) -> None:
        super().on_message_complete()
        self._stop_waiting()

    def _wait_for(self, what: Literal["head", "body"]) -> None:
        self._stop_waiting()
        self._waiting_for = what
        self._since = self.loop.time()
        self._timer = self.loop.call_later(self._timeout_s(), self._check)

    def _stop_waiting(self) -> None:
        self._waiting_for = None
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def _timeout_s(self) -> float:
        if self._waiting_for == "head":
            return self.limits.header_timeout_s
        return self.limits.body_timeout_s

    def _servers_wait(self) -> bool:
        """Whether what the client has not sent waits on the server."""
        if self.flow.read_paused:
            return True
        cycle = self.cycle  # while a head is awaited: the last request's
        if cycle is None:
            return False
        if self._waiting_for == "body":
            return cycle.waiting_for_100_continue
        return not cycle.response_complete

    def _check(self) -> None:
        self._timer = None
        if self._waiting_for is None or self.transport.is_closing():
            return
        now = self.loop.time()
        if self._servers_wait():
            self._since = now
        left = self._since + self._timeout_s() - now
        if left > 0:
            self._timer = self.loop.call_later(left, self._check)
            return
        head = self._waiting_for == "head"
        self._waiting_for = None
        CLOSED.labels(self.limits.listener, "header_timeout" if head else "body_timeout").inc()
        cycle = self.cycle  # for a head: the last request's, answered; for a body: its own
        if head or not cycle.response_started:
            if not head:
                # The app's answer, if it still comes, goes nowhere; its `receive` returns
                # `http.disconnect`.
                cycle.disconnected = True
                cycle.message_event.set()
            self.transport.write(TIMED_OUT)
        self.transport.close()
