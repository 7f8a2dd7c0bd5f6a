"""The whole stack as it would be deployed, on this machine, for a load test: Redis, the
fake SerpAPI with a profile's upstream latencies, the search adapter on the SerpAPI
backend, policy-sim with the profile's model latencies, N orchestrator workers and the
gateway (as M processes), with API keys made for the test."""

import contextlib
import hashlib
import secrets
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from harness.procs import (
    start_fake_serpapi,
    start_gateway,
    start_policy_sim,
    start_search_adapter,
    start_worker,
)
from hypereyes_cli.supervisor import Process, redis_server
from loadtests.profiles import Profile

FAKE_SERPAPI_KEY = "test-key"  # what tests/fakes/serpapi.py accepts by default


@dataclass
class Stack:
    gateway: str
    redis_url: str
    keys: list[str]
    processes: dict[str, Process] = field(default_factory=dict)
    """Each process by name (`worker-1`, …): their CPU time is part of the report."""
    ports: dict[str, list[int]] = field(default_factory=dict)
    """Each service's ports by its compose name, for Prometheus to scrape."""


def _port(url: str) -> int:
    return int(url.rpartition(":")[2])


def _keys(count: int, folder: Path) -> tuple[list[str], Path]:
    keys = [f"hx-load-{i:04d}-{secrets.token_urlsafe(12)}" for i in range(count)]
    digests = folder / "api_keys"
    digests.write_text("".join(hashlib.sha256(k.encode()).hexdigest() + "\n" for k in keys))
    return keys, digests


@contextlib.contextmanager
def local_stack(
    profile: Profile, *, workers: int = 2, gateway_workers: int = 1, keys: int = 256
) -> Iterator[Stack]:
    """Every process of the stack, started and healthy; stopped in reverse on exit.
    Many keys, so that the per-key limits (60 asks a minute, 8 runs at once) hold the
    traffic of many users, as in production, not of one."""
    folder = Path(tempfile.mkdtemp(prefix="hx-loadtest-"))
    started: list[tuple[str, Process, str]] = []

    def keep(name: str, service: str, proc_url: tuple[Process, str]) -> str:
        started.append((name, *proc_url))
        stack.processes[name] = proc_url[0]
        stack.ports.setdefault(service, []).append(_port(proc_url[1]))
        return proc_url[1]

    with redis_server() as redis_url:
        made, digests = _keys(keys, folder)
        stack = Stack(gateway="", redis_url=redis_url, keys=made)
        try:
            fake = keep("fake-serpapi", "fake-serpapi", start_fake_serpapi())
            if profile.serpapi:
                httpx.post(f"{fake}/_control/config", json=profile.serpapi).raise_for_status()
            search = keep(
                "search-adapter",
                "search-adapter",
                start_search_adapter(
                    {
                        "REDIS_URL": redis_url,
                        "SEARCH_BACKEND": "serpapi",
                        "SERPAPI_API_KEY": FAKE_SERPAPI_KEY,
                        "SERPAPI_BASE_URL": fake,
                        "SEARCH_URL_SIGNING_KEY": secrets.token_urlsafe(24),
                    }
                ),
            )
            policy = keep("policy-sim", "policy-sim", start_policy_sim(dict(profile.policy)))
            for i in range(1, workers + 1):
                env = {"REDIS_URL": redis_url, "POLICY_URL": f"{policy}/v1", "SEARCH_URL": search}
                keep(f"worker-{i}", "orchestrator", start_worker(env))
            stack.gateway = keep(
                "gateway",
                "gateway",
                start_gateway(
                    {
                        "REDIS_URL": redis_url,
                        "HYPEREYES_API_KEYS_FILE": str(digests),
                        "GATEWAY_WORKERS": str(gateway_workers),
                    }
                ),
            )
            yield stack
        finally:
            for _, proc, _ in reversed(started):
                proc.stop()
            digests.unlink(missing_ok=True)
            folder.rmdir()
