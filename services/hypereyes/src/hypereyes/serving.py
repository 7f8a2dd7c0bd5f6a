"""One way to start a service: `python -m <package> [--host H] [--port P]`."""

import argparse
import gc
import sys
from collections.abc import Callable
from typing import TypeVar

import uvicorn
from fastapi import FastAPI
from pydantic import ValidationError

from hypereyes.settings import ServiceSettings
from hypereyes.telemetry import setup_logging, setup_tracing

S = TypeVar("S", bound=ServiceSettings)


def serve(
    package: str,
    settings_type: type[S],
    create_app: Callable[[S], FastAPI],
    *,
    startup_errors: tuple[type[Exception], ...] = (),
) -> None:
    """Read flags and the environment, set up logging and tracing, build the app, run it.

    A bad setting, or one of `startup_errors` raised while building the app (a corpus that
    doesn't load, a script that doesn't parse), ends the process with its message.
    """
    port = settings_type.model_fields["PORT"].default
    parser = argparse.ArgumentParser(prog=f"python -m {package}")
    parser.add_argument("--host", help="interface to listen on (default: HOST or 127.0.0.1)")
    parser.add_argument("--port", type=int, help=f"port (default: PORT or {port})")
    args = parser.parse_args()
    try:
        settings = settings_type.from_env(HOST=args.host, PORT=args.port)
    except ValidationError as exc:
        sys.exit(f"invalid configuration: {exc}")
    setup_logging(settings.LOG_LEVEL)
    setup_tracing(package.replace("_", "-"), settings)
    try:
        app = create_app(settings)
    except startup_errors as exc:
        sys.exit(f"{package}: {exc}")
    # What start-up made (modules, schemas: most of the heap) lives as long as the process:
    # kept out of the collector, its full passes no longer stall the event loop for tens of
    # ms while thousands of clients wait (docs/orchestrator.md#following-many-runs).
    gc.freeze()
    uvicorn.run(
        app,
        host=settings.HOST,
        port=settings.PORT,
        log_level=settings.LOG_LEVEL.lower(),
        access_log=False,
    )
