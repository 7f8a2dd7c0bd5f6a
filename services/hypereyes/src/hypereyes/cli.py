"""The `hypereyes` command. `hypereyes up` runs the stack on this machine, no Docker needed.

Today the stack is Redis, the search adapter, policy-sim (unless POLICY_URL names a real
vLLM) and one orchestrator worker; the gateway joins it when it lands.
"""

import argparse
import contextlib
import os
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from types import FrameType

from hypereyes.supervisor import (
    Process,
    port_is_free,
    redis_reachable,
    redis_server,
)

DEFAULT_REDIS_URL = "redis://127.0.0.1:6379/0"


@contextlib.contextmanager
def _redis(url: str | None) -> Iterator[str]:
    """REDIS_URL when set; else the local Redis on 6379 when up; else a private one."""
    if url:
        if not redis_reachable(url):
            raise SystemExit(f"hypereyes up: REDIS_URL {url} is not reachable")
        yield url
    elif redis_reachable(DEFAULT_REDIS_URL):
        yield DEFAULT_REDIS_URL
    else:
        with redis_server() as started:
            print(f"started redis-server at {started}")
            yield started


def _examples(search_url: str) -> str:
    return (
        "search:\n"
        f"  curl -s {search_url}/v1/search -H 'content-type: application/json' \\\n"
        """    -d '{"entries": [{"text": "first woman to command a Space Shuttle"}]}'\n"""
        "a run, through the worker:\n"
        "  .venv/bin/python -m hypereyes_orchestrator.cli submit --image demo/two_people.jpg \\\n"
        "    --question 'Who are the two people in this picture?'"
    )


@dataclass(frozen=True)
class _Service:
    name: str
    module: str
    port: int
    ready_path: str
    port_flag: str


def _start(service: _Service, host: str, env: dict[str, str]) -> Process:
    proc = Process(
        service.name,
        [sys.executable, "-m", service.module, "--host", host, "--port", str(service.port)],
        env=env,
    )
    try:
        proc.wait_healthy(f"http://{host}:{service.port}{service.ready_path}", timeout_s=60)
    except (RuntimeError, TimeoutError) as exc:
        proc.stop()
        raise SystemExit(f"hypereyes up: the {service.name} did not start: {exc}") from None
    print(f"{service.name}: http://{host}:{service.port} (log: {proc.log_path})", flush=True)
    return proc


def up(host: str, search_port: int, policy_port: int, worker_port: int) -> None:
    services = [
        _Service("search adapter", "hypereyes_search", search_port, "/readyz", "--search-port")
    ]
    policy_url = os.environ.get("POLICY_URL")
    if not policy_url:
        policy_url = f"http://{host}:{policy_port}/v1"
        services.append(
            _Service(
                "policy simulator", "hypereyes_policy_sim", policy_port, "/health", "--policy-port"
            )
        )
    services.append(
        _Service(
            "orchestrator worker", "hypereyes_orchestrator", worker_port, "/readyz", "--worker-port"
        )
    )
    for service in services:
        if not port_is_free(host, service.port):
            raise SystemExit(
                f"hypereyes up: port {service.port} on {host} is taken; stop what uses it "
                f"or choose another with {service.port_flag}"
            )
    with _redis(os.environ.get("REDIS_URL")) as redis_url:
        children: list[Process] = []
        try:
            search_url = f"http://{host}:{search_port}"
            env = {"REDIS_URL": redis_url, "POLICY_URL": policy_url, "SEARCH_URL": search_url}
            for service in services:
                children.append(_start(service, host, env))
            print(f"try:\n{_examples(search_url)}\nCtrl-C stops everything.", flush=True)
            if not _wait_for_signal(children):
                raise SystemExit(1)
            print("stopping…")
        finally:
            for child in children:
                child.stop()


def _wait_for_signal(children: list[Process]) -> bool:
    """Until Ctrl-C or SIGTERM (True), or until a child exits by itself (False)."""
    stop = False

    def handle(signum: int, frame: FrameType | None) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGINT, handle)
    signal.signal(signal.SIGTERM, handle)
    while not stop:
        for child in children:
            if not child.alive():
                print(f"{child.name} exited; its log:\n{child.log()[-3000:]}", file=sys.stderr)
                return False
        time.sleep(0.2)
    return True


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="hypereyes", description="HyperEyes Serve")
    commands = parser.add_subparsers(dest="command", required=True)
    up_parser = commands.add_parser("up", help="run the stack on this machine")
    up_parser.add_argument("--host", default="127.0.0.1")
    up_parser.add_argument("--search-port", type=int, default=8090)
    up_parser.add_argument(
        "--policy-port", type=int, default=8000, help="policy-sim's port (unless POLICY_URL)"
    )
    up_parser.add_argument("--worker-port", type=int, default=8091, help="the worker's /metrics")
    args = parser.parse_args(argv)
    if args.command == "up":
        up(args.host, args.search_port, args.policy_port, args.worker_port)


if __name__ == "__main__":
    main()
