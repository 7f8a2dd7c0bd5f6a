"""`hypereyes up`: the whole stack on this machine, no Docker needed.

Redis (REDIS_URL when set, and it says so; else a private one of its own, append-only
in `.hypereyes/redis`: never a Redis it was not given), the search adapter (the local
demo corpus unless a SerpAPI key is set), policy-sim unless POLICY_URL names a real vLLM,
orchestrator workers and the gateway, as child processes (the harness's `StackSpec`).
Every port is checked before anything starts; all start at once, and the addresses and
examples are printed once every one is healthy. A development API key is made once
(`.hypereyes/dev_api_key`) unless HYPEREYES_API_KEYS is set. Ctrl-C stops everything; so
does any child exiting, with the end of its log.
"""

import contextlib
import dataclasses
import hashlib
import os
import secrets
import shlex
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from urllib.parse import urlsplit, urlunsplit

from hypereyes_harness.procs import GATEWAY, POLICY, SEARCH, WORKER, Service
from hypereyes_harness.stack import Ports as StackPorts
from hypereyes_harness.stack import StackSpec, start
from hypereyes_harness.supervisor import (
    Process,
    port_is_free,
    redis_reachable,
    redis_server,
    stop_all,
)

DEV_KEY_FILE = Path(".hypereyes/dev_api_key")
REDIS_FOLDER = Path(".hypereyes/redis")
"""The private Redis's data: runs and the search cache outlive a restart of `up`."""
DEMO_IMAGE = "demo/two_people.jpg"
DEMO_QUESTION = "Who are the two people in this picture?"
TEXT_QUESTION = "Who was Grace Hopper?"
"""A question with no image: `hypereyes ask` asks those too."""


@contextlib.contextmanager
def _redis(url: str | None) -> Iterator[str]:
    """REDIS_URL when set; else a private Redis, its append-only file kept in
    REDIS_FOLDER (runs and the search cache outlive a restart of `up`)."""
    if url:
        shown = _without_password(url)
        if not redis_reachable(url):
            raise SystemExit(f"hypereyes up: REDIS_URL {shown} is not reachable")
        print(f"using the Redis at REDIS_URL: {shown}", flush=True)
        yield url
        return
    with redis_server(folder=REDIS_FOLDER) as started:
        print(f"started a private redis-server at {started} (append-only, in {REDIS_FOLDER})")
        yield started


def _without_password(url: str) -> str:
    """A Redis URL fit to print: its password, if any, replaced."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f":{parts.password}@", ":***@", 1)
    return urlunsplit(parts._replace(netloc=netloc))


def dev_key() -> str:
    """The development API key: made once, kept (owner-only) for the next `up`."""
    if DEV_KEY_FILE.exists():
        return DEV_KEY_FILE.read_text().strip()
    key = "hx-dev-" + secrets.token_urlsafe(24)
    DEV_KEY_FILE.parent.mkdir(exist_ok=True)
    DEV_KEY_FILE.touch(mode=0o600)
    DEV_KEY_FILE.write_text(key + "\n")
    return key


def _examples(gateway_url: str, key: str | None) -> str:
    """Commands to paste into a shell. With no `key` (HYPEREYES_API_KEYS was set: the keys
    are the user's), they read HYPEREYES_API_KEY: in double quotes for the shell to expand,
    from `os.environ` in the Python (its heredoc is quoted: the shell expands nothing)."""
    if key is None:
        header = '"Authorization: Bearer $HYPEREYES_API_KEY"'
        api_key = 'os.environ["HYPEREYES_API_KEY"]'
        intro = "try, with HYPEREYES_API_KEY set to one of your keys:"
    else:
        header = shlex.quote(f"Authorization: Bearer {key}")
        api_key = repr(key)
        intro = "try:"
    return f"""{intro}
  curl -s {gateway_url}/v1/ask -H {header} \\
    -F image=@{DEMO_IMAGE} -F question={shlex.quote(DEMO_QUESTION)}
  .venv/bin/hypereyes ask --url {gateway_url} {DEMO_IMAGE} {shlex.quote(DEMO_QUESTION)}
  .venv/bin/hypereyes ask --url {gateway_url} {shlex.quote(TEXT_QUESTION)}
  .venv/bin/python - <<'PY'
import base64, os, openai
image = base64.b64encode(open("{DEMO_IMAGE}", "rb").read()).decode()
client = openai.OpenAI(base_url="{gateway_url}/v1", api_key={api_key})
reply = client.chat.completions.create(model="hypereyes", messages=[{{"role": "user", "content": [
    {{"type": "text", "text": "{DEMO_QUESTION}"}},
    {{"type": "image_url", "image_url": {{"url": "data:image/jpeg;base64," + image}}}}]}}])
print(reply.choices[0].message.content)
PY"""


@dataclass(frozen=True)
class Ports:
    """Where `up` listens by default, each moved by its flag."""

    search: int = 8090
    search_public: int = 8089
    policy: int = 8000
    worker: int = 8091
    gateway: int = 8080


def _label(service: Service, gateway_workers: int) -> str:
    """What `up` calls a service when it prints where it listens."""
    if service.kind == WORKER:
        return "orchestrator worker" + (f" {service.replica}" if service.replica else "")
    if service.kind == GATEWAY and gateway_workers > 1:
        return f"gateway ({gateway_workers} processes)"
    return {SEARCH: "search adapter", POLICY: "policy simulator"}.get(service.kind, service.kind)


def _spec(host: str, ports: Ports, redis_url: str, workers: int, gateway_workers: int) -> StackSpec:
    public = os.environ.get("PUBLIC_BASE_URL")
    return StackSpec(
        redis_url,
        StackPorts(
            search=[ports.search],
            search_public=[ports.search_public],
            policy=ports.policy,
            workers=[ports.worker + n for n in range(workers)],
            gateways=[ports.gateway],
        ),
        host=host,
        policy_url=os.environ.get("POLICY_URL") or None,
        public_base_url=public or None,
        # One token for this stack's services: what they send each other.
        common={
            "HYPEREYES_SERVICE_TOKEN": os.environ.get("HYPEREYES_SERVICE_TOKEN")
            or secrets.token_urlsafe(32)
        },
        gateway={"GATEWAY_WORKERS": str(gateway_workers)},
    )


def _check_ports(spec: StackSpec, ports: Ports, gateway_workers: int) -> None:
    """Every port free before anything starts: a taken one names its service and the flag
    that moves it."""
    flags = {
        ports.search: "--search-port",
        ports.search_public: "--search-public-port",
        ports.policy: "--policy-port",
        ports.gateway: "--gateway-port",
    }
    for service in spec.services():
        label = _label(service, gateway_workers)
        listeners = [
            (service.port, label),
            *((p, f"{label}'s {what} listener") for p, what in service.also),
        ]
        for port, what in listeners:
            if port_is_free(spec.host, port):
                continue
            flag = flags.get(port, "--worker-port")
            raise SystemExit(
                f"hypereyes up: port {port} on {spec.host} ({what}) is taken; stop what uses "
                f'it or move it with {flag} (make up UP_ARGS="{flag} PORT")'
            )


def up(host: str, ports: Ports, *, workers: int = 1, gateway_workers: int = 1) -> None:
    """The stack, with `workers` orchestrator workers on the ports from `ports.worker` on
    (each its own process: runs spread over them through the one Redis stream) and
    `gateway_workers` gateway processes on `ports.gateway`, all started at once."""
    _check_ports(_spec(host, ports, "", workers, gateway_workers), ports, gateway_workers)
    with _redis(os.environ.get("REDIS_URL")) as redis_url:
        spec = _spec(host, ports, redis_url, workers, gateway_workers)
        key = None if os.environ.get("HYPEREYES_API_KEYS") else dev_key()
        if key is not None:
            digest = hashlib.sha256(key.encode()).hexdigest()
            spec = dataclasses.replace(spec, common={**spec.common, "HYPEREYES_API_KEYS": digest})
            print(f"development API key: {key} (kept in {DEV_KEY_FILE})", flush=True)
        services = spec.services()
        try:
            children = start(services, timeout_s=60)
        except (RuntimeError, TimeoutError) as exc:
            raise SystemExit(f"hypereyes up: the stack did not start: {exc}") from None
        try:
            for service, child in zip(services, children, strict=True):
                label = _label(service, gateway_workers)
                print(f"{label}: {service.url} (log: {child.log_path})", flush=True)
            gateway_url = spec.gateways[0].url
            viewer = "the development API key" if key else "an API key"
            print(f"run viewer: {gateway_url}/ (enter {viewer} there once)", flush=True)
            print(f"{_examples(gateway_url, key)}\nCtrl-C stops everything.", flush=True)
            if not _wait_for_signal(children):
                raise SystemExit(1)
            print("stopping…")
        finally:
            stop_all(children)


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
