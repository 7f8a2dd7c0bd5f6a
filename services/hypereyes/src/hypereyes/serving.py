"""One way to start a service: `python -m <package> [--host H] [--port P]`."""

import argparse
import gc
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import uvicorn
from fastapi import FastAPI
from pydantic import ValidationError
from uvicorn.config import STARTUP_FAILURE

from hypereyes import multiprocess
from hypereyes.settings import ServiceSettings
from hypereyes.telemetry import setup_logging, setup_tracing

S = TypeVar("S", bound=ServiceSettings)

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
    """

    package: str
    settings_type: type[S]
    create_app: Callable[[S], FastAPI]
    startup_errors: tuple[type[Exception], ...] = ()
    processes: Callable[[S], int] = lambda settings: 1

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
        processes = self.processes(settings)
        if processes == 1:
            _run(self._build(settings), settings)
            return
        try:
            self.create_app(settings)  # a bad setting stops the start here, not in each worker
        except self.startup_errors as exc:
            sys.exit(f"{self.package}: {exc}")
        # The workers read the same settings: the flags' too.
        os.environ |= {"HOST": settings.HOST, "PORT": str(settings.PORT)}
        with multiprocess.shared_samples():
            _run(f"{self.package}.__main__:app", settings, factory=True, workers=processes)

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


def _run(app: FastAPI | str, settings: ServiceSettings, **processes: Any) -> None:
    uvicorn.run(
        app,
        host=settings.HOST,
        port=settings.PORT,
        log_level=settings.LOG_LEVEL.lower(),
        access_log=False,
        timeout_keep_alive=KEEP_ALIVE_S,
        **processes,
    )
