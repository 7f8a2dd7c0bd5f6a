"""One way to start a service: `python -m <package> [--host H] [--port P]`."""

import argparse
import asyncio
import gc
import logging
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import FrameType
from typing import Any, Generic, TypeVar

import uvicorn
from fastapi import FastAPI
from pydantic import ValidationError
from uvicorn.config import STARTUP_FAILURE

from hypereyes import multiprocess
from hypereyes.connection_limits import ConnectionLimits, DescriptorsShort, fit_descriptors
from hypereyes.redis_client import RedisAccessDenied, check_access
from hypereyes.settings import ServiceSettings
from hypereyes.telemetry import setup_logging, setup_tracing

S = TypeVar("S", bound=ServiceSettings)


@dataclass(frozen=True)
class Listener:
    """A further port of a service's process, and the app it serves; `name` names it in
    the connection metrics, `max_connections` is its cap (default: HTTP_MAX_CONNECTIONS)."""

    app: FastAPI
    host: str
    port: int
    name: str
    max_connections: int | None = None


KEEP_ALIVE_S = 75
"""How long an idle connection is kept open: longer than the clients and load balancers in
front keep theirs (60 s is common), so that the server never closes one just as a client
reuses it (a POST on it then fails with a broken pipe; uvicorn's default is 5 s)."""


@dataclass(frozen=True)
class Service(Generic[S]):
    """How a service's process is made: its settings, its app, what may stop its start.

    `processes` says how many processes serve its port (a setting of the service's; 1 by
    default). With more than one, uvicorn's supervisor keeps them (restarting one that
    dies), each builds the app with `app` — the factory `<package>.__main__:app` must
    name — and their metrics are served as one (`hypereyes.multiprocess`).

    `listeners` are further ports the process serves beside its own, each with an app of
    its own made with the main one (sharing its state, started and stopped with it): the
    search adapter's public listener, which answers signed images and nothing else.

    Every listener bounds its connections (`hypereyes.connection_limits`): the time a
    request's head and body may take to arrive, and how many may be open, each with a cap
    of its own, so that one listener's flood never takes what another needs.
    """

    package: str
    settings_type: type[S]
    create_app: Callable[[S], FastAPI]
    startup_errors: tuple[type[Exception], ...] = ()
    processes: Callable[[S], int] = lambda settings: 1
    listeners: Callable[[S, FastAPI], Sequence[Listener]] = lambda settings, app: ()
    uses_redis: bool = True
    """Whether it reaches Redis: then credentials Redis refuses stop its start."""

    def serve(self) -> None:
        """Read flags and the environment, set up logging and tracing, build the app, run
        it. A bad setting, or one of `startup_errors` raised while building the app (a
        corpus that doesn't load, a script that doesn't parse), ends the process with its
        message."""
        port = self.settings_type.model_fields["PORT"].default
        parser = argparse.ArgumentParser(prog=f"python -m {self.package}")
        parser.add_argument("--host", help="interface to listen on (default: HOST or 127.0.0.1)")
        parser.add_argument("--port", type=int, help=f"port (default: PORT or {port})")
        args = parser.parse_args()
        try:
            settings = self.settings_type.from_env(HOST=args.host, PORT=args.port)
        except ValidationError as exc:
            sys.exit(f"invalid configuration: {exc}")
        setup_logging(settings.LOG_LEVEL)
        if self.uses_redis:
            self._check_redis(settings)
        processes = self.processes(settings)
        if processes == 1:
            try:
                app = self._build(settings)
            except self.startup_errors as exc:
                sys.exit(f"{self.package}: {exc}")
            _run(app, settings, listeners=self.listeners(settings, app))
            return
        try:
            self.create_app(settings)  # a bad setting stops the start here, not in each worker
        except self.startup_errors as exc:
            sys.exit(f"{self.package}: {exc}")
        # The workers read the same settings: the flags' too.
        os.environ |= {"HOST": settings.HOST, "PORT": str(settings.PORT)}
        with multiprocess.shared_samples():
            _run(f"{self.package}.__main__:app", settings, factory=True, workers=processes)

    def _check_redis(self, settings: S) -> None:
        try:
            unreachable = check_access(settings)
        except RedisAccessDenied as exc:
            sys.exit(f"{self.package}: {exc}")
        if unreachable:
            logging.getLogger(self.package).warning("%s", unreachable)

    def app(self) -> FastAPI:
        """The app of one of the service's processes, from the environment its supervisor
        left (uvicorn's factory in each worker process)."""
        settings = self.settings_type.from_env()
        setup_logging(settings.LOG_LEVEL)
        try:
            return self._build(settings)
        except self.startup_errors as exc:
            print(f"{self.package}: {exc}", file=sys.stderr)
            # uvicorn's supervisor stops on this exit code instead of restarting the worker.
            sys.exit(STARTUP_FAILURE)

    def _build(self, settings: S) -> FastAPI:
        setup_tracing(self.package.replace("_", "-"), settings)
        app = self.create_app(settings)
        # What start-up made (modules, schemas: most of the heap) lives as long as the
        # process: kept out of the collector, its full passes no longer stall the event loop
        # for tens of ms while thousands of clients wait (docs/orchestrator.md#following-many-runs).
        gc.freeze()
        return app


def _run(
    app: FastAPI | str,
    settings: ServiceSettings,
    listeners: Sequence[Listener] = (),
    **processes: Any,
) -> None:
    main_limits = _limits("main", settings.HTTP_MAX_CONNECTIONS, settings)
    further = [
        _limits(listener.name, listener.max_connections or settings.HTTP_MAX_CONNECTIONS, settings)
        for listener in listeners
    ]
    try:
        fit_descriptors([main_limits, *further])
    except DescriptorsShort as exc:
        sys.exit(f"invalid configuration: {exc}")
    options: dict[str, Any] = {
        "host": settings.HOST,
        "port": settings.PORT,
        "log_level": settings.LOG_LEVEL.lower(),
        "access_log": False,
        "timeout_keep_alive": KEEP_ALIVE_S,
        # None of our services serves WebSockets: an upgraded connection would leave the
        # limits' protocol, so an `Upgrade` is answered as plain HTTP.
        "ws": "none",
    }
    if not listeners:
        uvicorn.run(app, **options | _bound(main_limits), **processes)
        return
    others = [
        uvicorn.Server(
            # No lifespan: the main app's owns what they share.
            uvicorn.Config(listener.app, **options | _at(listener) | _bound(limits), lifespan="off")
        )
        for listener, limits in zip(listeners, further, strict=True)
    ]
    main = _Main(uvicorn.Config(app, **options | _bound(main_limits)), others)
    with asyncio.Runner(loop_factory=main.config.get_loop_factory()) as runner:
        runner.run(_serve_all(main, others))
    if not main.started:
        sys.exit(STARTUP_FAILURE)


def _at(listener: Listener) -> dict[str, Any]:
    return {"host": listener.host, "port": listener.port}


def _limits(name: str, max_connections: int, settings: ServiceSettings) -> ConnectionLimits:
    return ConnectionLimits(
        listener=name,
        max_connections=max_connections,
        header_timeout_s=settings.HTTP_HEADER_TIMEOUT_S,
        body_timeout_s=settings.HTTP_BODY_TIMEOUT_S,
    )


def _bound(limits: ConnectionLimits) -> dict[str, Any]:
    return {"http": limits.protocol(), "backlog": limits.backlog}


class _Main(uvicorn.Server):
    """The main listener's server: the signal that stops it (SIGTERM) stops the others."""

    def __init__(self, config: uvicorn.Config, others: Sequence[uvicorn.Server]) -> None:
        super().__init__(config)
        self._others = others

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        super().handle_exit(sig, frame)
        for other in self._others:
            other.should_exit = True


async def _serve_all(main: uvicorn.Server, others: Sequence[uvicorn.Server]) -> None:
    # Only `serve` takes the signals; the others run uvicorn's loop without (`_serve`).
    await asyncio.gather(main.serve(), *(other._serve() for other in others))
