"""Our services and the fake SerpAPI as real processes, for tests and benchmarks.

Every process started here, and every client made in the same process, shares one
service token: `SERVICE_TOKEN`, set in this process's environment at import (unless one
is there already) and inherited by the children, as a deployment sets it on each pod."""

import concurrent.futures
import os
import secrets
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from hypereyes.service_token import bearer, outgoing
from hypereyes_harness.supervisor import Process, free_port, free_ports, stop_all

ROOT = Path(__file__).resolve().parents[3]
"""The repository: the services run from it (the demo corpus), the fakes are in it."""
SERVICE_TOKEN = os.environ.setdefault("HYPEREYES_SERVICE_TOKEN", secrets.token_urlsafe(32))
SERVICE_AUTH = bearer(outgoing(SERVICE_TOKEN))
"""What a test's own HTTP client sends to an internal API."""


def start_fake_serpapi(
    port: int | None = None, latency_ms: float = 0, log_dir: Path | None = None
) -> tuple[Process, str]:
    port = port or free_port()
    proc = Process(
        "fake-serpapi",
        [sys.executable, str(ROOT / "tests/fakes/serpapi.py"), "--port", str(port)],
        cwd=ROOT,
        log_dir=log_dir,
    )
    url = f"http://127.0.0.1:{port}"
    proc.wait_healthy(f"{url}/healthz")
    if latency_ms:
        httpx.post(f"{url}/_control/config", json={"latency_ms": latency_ms}).raise_for_status()
    return proc, url


def start_fake_judge() -> tuple[Process, str]:
    """The fake LLM judge (`tests/fakes/judge.py`); its OpenAI base URL is `…/v1`."""
    port = free_port()
    argv = [sys.executable, str(ROOT / "tests/fakes/judge.py"), "--port", str(port)]
    proc = Process("fake-judge", argv, cwd=ROOT)
    url = f"http://127.0.0.1:{port}"
    proc.wait_healthy(f"{url}/healthz")
    return proc, url


SEARCH, POLICY, WORKER, GATEWAY = "search-adapter", "policy-sim", "orchestrator", "gateway"
"""Each service by its compose name, which its processes and its Prometheus jobs carry."""
MODULES = {
    SEARCH: "hypereyes_search",
    POLICY: "hypereyes_policy_sim",
    WORKER: "hypereyes_orchestrator",
    GATEWAY: "hypereyes_gateway",
}
"""What `python -m` runs for each."""


@dataclass(frozen=True)
class Service:
    """One process of a service as it is started: `python -m module --host H --port P`,
    its settings in `env`, healthy once `ready` answers 200."""

    kind: str
    """Its compose name (`orchestrator`), which its Prometheus job carries."""
    module: str
    ready: str
    port: int
    env: Mapping[str, str] = field(default_factory=dict)
    host: str = "127.0.0.1"
    also: tuple[tuple[int, str], ...] = ()
    """Further ports it listens on, and what each is (its `SEARCH_PUBLIC_PORT`)."""
    replica: int | None = None
    """Its number among several (from 1), or None if it runs alone."""

    @property
    def name(self) -> str:
        """What its process and log are called: `orchestrator`, `orchestrator-2`."""
        return self.kind if self.replica is None else f"{self.kind}-{self.replica}"

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self, log_dir: Path | None = None, timeout_s: float = 30.0) -> Process:
        """Started and healthy; its log in `log_dir` (default: the system's temporary
        folder). If it is not healthy in `timeout_s` it is stopped, not left running."""
        argv = [sys.executable, "-m", self.module, "--host", self.host, "--port", str(self.port)]
        proc = Process(self.name, argv, env=dict(self.env), cwd=ROOT, log_dir=log_dir)
        try:
            proc.wait_healthy(f"{self.url}{self.ready}", timeout_s=timeout_s)
        except (TimeoutError, RuntimeError):
            proc.stop()
            raise
        return proc


def start_service(
    kind: str,
    ready: str,
    env: dict[str, str],
    port: int | None = None,
    log_dir: Path | None = None,
) -> tuple[Process, str]:
    """One service as a child process, on `port` (default: a free one), once `ready`
    answers."""
    service = Service(kind, MODULES[kind], ready, port or free_port(), env)
    return service.start(log_dir), service.url


def start_search_adapter(
    env: dict[str, str], port: int | None = None, log_dir: Path | None = None
) -> tuple[Process, str]:
    """The adapter; its public listener (signed images only) on a port of its own, which
    `PUBLIC_BASE_URL` names (an `env` that sets SEARCH_PUBLIC_PORT keeps it)."""
    internal, public = free_ports(2)  # two at once: never the same one twice
    port = port or internal
    public = int(env.get("SEARCH_PUBLIC_PORT") or public)
    env = {
        "SEARCH_PUBLIC_PORT": str(public),
        "PUBLIC_BASE_URL": f"http://127.0.0.1:{public}",
        **env,
    }
    proc, url = start_service(SEARCH, "/readyz", env, port, log_dir)
    PUBLIC_URLS[url] = f"http://127.0.0.1:{public}"
    return proc, url


PUBLIC_URLS: dict[str, str] = {}
"""Each adapter's public listener, by its internal URL (`start_search_adapter`'s)."""


def start_policy_sim(
    env: dict[str, str], port: int | None = None, log_dir: Path | None = None
) -> tuple[Process, str]:
    return start_service(POLICY, "/health", env, port, log_dir)


def start_worker(
    env: dict[str, str], port: int | None = None, log_dir: Path | None = None
) -> tuple[Process, str]:
    """An orchestrator worker; `env` needs REDIS_URL, POLICY_URL and SEARCH_URL."""
    return start_service(WORKER, "/readyz", env, port, log_dir)


def start_gateway(
    env: dict[str, str], port: int | None = None, log_dir: Path | None = None
) -> tuple[Process, str]:
    """The gateway; `env` needs REDIS_URL and HYPEREYES_API_KEYS."""
    return start_service(GATEWAY, "/healthz", env, port, log_dir)


TEARDOWN_GRACE_S = 2.0
"""How long a test's processes may take to stop at its end before SIGKILL. What they would
finish (a worker's drain of its running runs, 30 s by default; policy-sim's slow answers
still in flight) matters to no one once the test is done: a test of shutdown stops its
processes itself."""


def start_all(
    starts: Sequence[Callable[[], tuple[Process, str]]],
) -> list[tuple[Process, str]]:
    """Each `start_…` (bound to its arguments) at once, in threads: the processes and
    their URLs once all are healthy. If one fails, those that started are stopped and its
    error raised."""
    with concurrent.futures.ThreadPoolExecutor(len(starts)) as pool:
        futures = [pool.submit(start) for start in starts]
        concurrent.futures.wait(futures)
    started = [future.result() for future in futures if future.exception() is None]
    for future in futures:
        if (failed := future.exception()) is not None:
            stop_all([proc for proc, _ in started])
            raise failed
    return started


class Processes:
    """Processes started for one test or module, stopped together at its end."""

    def __init__(self) -> None:
        self._procs: list[Process] = []

    def keep(self, started: tuple[Process, str]) -> tuple[Process, str]:
        """`keep(start_…(env))`: the started process and its URL, to stop later."""
        self._procs.append(started[0])
        return started

    def stop_all(self) -> None:
        stop_all(self._procs, TEARDOWN_GRACE_S)

    def print_logs(self, tail_chars: int = 4000) -> None:
        for proc in self._procs:
            print(f"----- {proc.name} (pid {proc.popen.pid}): the end of its log -----")
            print(proc.log()[-tail_chars:])
