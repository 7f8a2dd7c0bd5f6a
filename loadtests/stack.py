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

from hypereyes_harness.procs import start_fake_serpapi
from hypereyes_harness.stack import Ports, StackSpec
from hypereyes_harness.supervisor import Process, redis_server
from loadtests.profiles import Profile

FAKE_SERPAPI_KEY = "test-key"  # what tests/fakes/serpapi.py accepts by default


@dataclass
class Stack:
    gateway: str
    redis_url: str
    keys: list[str]
    processes: dict[str, Process] = field(default_factory=dict)
    """Each process by name (`orchestrator-1`, …): their CPU time is part of the report."""
    ports: dict[str, list[int]] = field(default_factory=dict)
    """Each service's ports by its compose name, for Prometheus to scrape."""


def _keys(count: int, folder: Path) -> tuple[list[str], Path]:
    keys = [f"hx-load-{i:04d}-{secrets.token_urlsafe(12)}" for i in range(count)]
    digests = folder / "api_keys"
    digests.write_text("".join(hashlib.sha256(k.encode()).hexdigest() + "\n" for k in keys))
    return keys, digests


@contextlib.contextmanager
def local_stack(
    profile: Profile, *, workers: int = 2, gateway_workers: int = 1, keys: int = 256
) -> Iterator[Stack]:
    """Every process of the stack, started at once and healthy; stopped on exit.
    Many keys, so that the per-key limits (60 asks a minute, 8 runs at once) hold the
    traffic of many users, as in production, not of one."""
    folder = Path(tempfile.mkdtemp(prefix="hx-loadtest-"))
    made, digests = _keys(keys, folder)
    fake, fake_url = start_fake_serpapi()
    try:
        if profile.serpapi:
            httpx.post(f"{fake_url}/_control/config", json=profile.serpapi).raise_for_status()
        with redis_server() as redis_url:
            spec = StackSpec(
                redis_url,
                Ports.free(workers=workers),
                search={
                    "SEARCH_BACKEND": "serpapi",
                    "SERPAPI_API_KEY": FAKE_SERPAPI_KEY,
                    "SERPAPI_BASE_URL": fake_url,
                    "SEARCH_URL_SIGNING_KEY": secrets.token_urlsafe(24),
                },
                policy=dict(profile.policy),
                gateway={
                    "HYPEREYES_API_KEYS_FILE": str(digests),
                    "GATEWAY_WORKERS": str(gateway_workers),
                },
            )
            with spec.running(grace_s=10.0) as procs:
                stack = Stack(spec.gateways[0].url, redis_url, made)
                stack.processes[fake.name] = fake
                stack.ports[fake.name] = [int(fake_url.rpartition(":")[2])]
                for service, proc in zip(spec.services(), procs, strict=True):
                    stack.processes[service.name] = proc
                    stack.ports.setdefault(service.kind, []).append(service.port)
                yield stack
    finally:
        fake.stop()
        digests.unlink(missing_ok=True)
        folder.rmdir()
