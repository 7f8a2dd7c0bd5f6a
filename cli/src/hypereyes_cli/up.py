"""`hypereyes up`: the whole stack on this machine, no Docker needed.

Redis (REDIS_URL, else one on 6379, else a private one, append-only in
`.hypereyes/redis`), the search adapter (the local demo corpus unless a SerpAPI key is
set), policy-sim unless POLICY_URL names a real vLLM, orchestrator workers and the gateway,
as child processes; each is waited on until it is healthy. A development API key is made
once (`.hypereyes/dev_api_key`) unless HYPEREYES_API_KEYS is set. Ctrl-C stops everything.
"""

import contextlib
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

from hypereyes_cli.supervisor import (
    Process,
    port_is_free,
    redis_reachable,
    redis_server,
)

DEFAULT_REDIS_URL = "redis://127.0.0.1:6379/0"
DEV_KEY_FILE = Path(".hypereyes/dev_api_key")
REDIS_FOLDER = Path(".hypereyes/redis")
"""The private Redis's data: runs and the search cache outlive a restart of `up`."""
DEMO_IMAGE = "demo/two_people.jpg"
DEMO_QUESTION = "Who are the two people in this picture?"


@contextlib.contextmanager
def _redis(url: str | None) -> Iterator[str]:
    """REDIS_URL when set; else the local Redis on 6379 when up; else a private one, its
    append-only file kept in REDIS_FOLDER."""
    if url:
        if not redis_reachable(url):
            raise SystemExit(f"hypereyes up: REDIS_URL {url} is not reachable")
        yield url
    elif redis_reachable(DEFAULT_REDIS_URL):
        yield DEFAULT_REDIS_URL
    else:
        with redis_server(folder=REDIS_FOLDER) as started:
            print(f"started redis-server at {started} (append-only, in {REDIS_FOLDER})")
            yield started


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
  .venv/bin/hypereyes ask {DEMO_IMAGE} {shlex.quote(DEMO_QUESTION)}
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
class _Service:
    name: str
    module: str
    port: int
    ready_path: str
    port_flag: str
    env: tuple[tuple[str, str], ...] = ()
    """Its own settings, on top of those every service gets."""
    also: tuple[tuple[int, str], ...] = ()
    """Further ports it listens on, and the flag that moves each."""


def _start(service: _Service, host: str, env: dict[str, str]) -> Process:
    proc = Process(
        service.name,
        [sys.executable, "-m", service.module, "--host", host, "--port", str(service.port)],
        env=env | dict(service.env),
    )
    try:
        proc.wait_healthy(f"http://{host}:{service.port}{service.ready_path}", timeout_s=60)
    except (RuntimeError, TimeoutError) as exc:
        proc.stop()
        raise SystemExit(f"hypereyes up: the {service.name} did not start: {exc}") from None
    print(f"{service.name}: http://{host}:{service.port} (log: {proc.log_path})", flush=True)
    return proc


@dataclass(frozen=True)
class Ports:
    search: int = 8090
    search_public: int = 8089
    policy: int = 8000
    worker: int = 8091
    gateway: int = 8080


def up(host: str, ports: Ports, *, workers: int = 1, gateway_workers: int = 1) -> None:
    """The stack, with `workers` orchestrator workers on the ports from `ports.worker` on
    (each its own process: runs spread over them through the one Redis stream) and
    `gateway_workers` gateway processes on `ports.gateway`."""
    search_port, policy_port = ports.search, ports.policy
    public_port = ports.search_public
    services = [
        _Service(
            "search adapter",
            "hypereyes_search",
            search_port,
            "/readyz",
            "--search-port",
            env=(
                ("SEARCH_PUBLIC_PORT", str(public_port)),
                (
                    "PUBLIC_BASE_URL",
                    os.environ.get("PUBLIC_BASE_URL", f"http://{host}:{public_port}"),
                ),
            ),
            also=((public_port, "--search-public-port"),),
        )
    ]
    policy_url = os.environ.get("POLICY_URL")
    if not policy_url:
        policy_url = f"http://{host}:{policy_port}/v1"
        services.append(
            _Service(
                "policy simulator", "hypereyes_policy_sim", policy_port, "/health", "--policy-port"
            )
        )
    services += [
        _Service(
            "orchestrator worker" if workers == 1 else f"orchestrator worker {n + 1}",
            "hypereyes_orchestrator",
            ports.worker + n,
            "/readyz",
            "--worker-port",
        )
        for n in range(workers)
    ]
    services += [
        _Service(
            "gateway" if gateway_workers == 1 else f"gateway ({gateway_workers} processes)",
            "hypereyes_gateway",
            ports.gateway,
            "/readyz",
            "--gateway-port",
            env=(("GATEWAY_WORKERS", str(gateway_workers)),),
        ),
    ]
    for service in services:
        for port, flag in ((service.port, service.port_flag), *service.also):
            if not port_is_free(host, port):
                raise SystemExit(
                    f"hypereyes up: port {port} on {host} is taken; stop what uses it "
                    f"or choose another with {flag}"
                )
    with _redis(os.environ.get("REDIS_URL")) as redis_url:
        children: list[Process] = []
        try:
            search_url = f"http://{host}:{search_port}"
            env = {
                "REDIS_URL": redis_url,
                "POLICY_URL": policy_url,
                "SEARCH_URL": search_url,
                # One token for this stack's services: what they send each other.
                "HYPEREYES_SERVICE_TOKEN": os.environ.get("HYPEREYES_SERVICE_TOKEN")
                or secrets.token_urlsafe(32),
            }
            key = None if os.environ.get("HYPEREYES_API_KEYS") else dev_key()
            if key is not None:
                env["HYPEREYES_API_KEYS"] = hashlib.sha256(key.encode()).hexdigest()
                print(f"development API key: {key} (kept in {DEV_KEY_FILE})", flush=True)
            for service in services:
                children.append(_start(service, host, env))
            gateway_url = f"http://{host}:{ports.gateway}"
            viewer = "the development API key" if key else "an API key"
            print(f"run viewer: {gateway_url}/ (enter {viewer} there once)", flush=True)
            print(f"{_examples(gateway_url, key)}\nCtrl-C stops everything.", flush=True)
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
