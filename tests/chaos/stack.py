"""The campaign's stack, every part a real process on this machine, each replica in a slot
a fault can take down and bring back: Redis on its append-only file, the fake SerpAPI
failing a fifth of its searches, two search-adapter replicas behind a balancer (their
Service), policy-sim with its fault control and request log, three workers and two
gateway replicas, each gateway on a port of its own (clients go to one, then the other)."""

import asyncio
import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from harness.faults import SEARCH_CAP, SERPAPI_FAULTS
from harness.procs import (
    SERVICE_AUTH,
    start_fake_serpapi,
    start_gateway,
    start_policy_sim,
    start_search_adapter,
    start_worker,
)
from hypereyes.redis_client import RedisClient, create_redis
from hypereyes.settings import ServiceSettings
from hypereyes_cli.supervisor import Process, RedisServer, free_port, free_ports
from hypereyes_gateway.auth import digest
from hypereyes_orchestrator.store import STREAM
from tests.balancer import Balancer
from tests.cluster import ClusterServers

API_KEY = "hx-chaos-key"
FAKE_SERPAPI_KEY = "test-key"  # what tests/fakes/serpapi.py accepts by default
WORKERS = 3
ADAPTERS = 2
GATEWAYS = 2
VISIBILITY_TIMEOUT_S = 3.0
POLICY_TIMEOUT_S = 4.0
"""Below the slow answers of a burst (6 s): those time out and are asked again."""
TTFT_MS = 1500
"""A turn lasts 0.75-2.25 s, a run about 5 s or more: faults land mid-run, on many runs."""


@dataclass
class Slot:
    """One replica: what starts it (on the same port each time, but workers), the process."""

    name: str
    port: int
    public_port: int = 0
    """An adapter's public listener (signed images)."""
    process: Process | None = None
    starts: int = 0


@dataclass
class ChaosStack:
    folder: Path
    redis: RedisServer | ClusterServers
    fake_serpapi: str = ""
    policy: str = ""
    balancer: Balancer | None = None
    public: Balancer | None = None
    """The adapters' public listeners behind their own Service, which SerpAPI reaches."""
    workers: list[Slot] = field(default_factory=list)
    adapters: list[Slot] = field(default_factory=list)
    gateways: list[Slot] = field(default_factory=list)
    _others: list[Process] = field(default_factory=list)

    @property
    def request_log(self) -> Path:
        return self.folder / "policy-answered.jsonl"

    @property
    def logs(self) -> Path:
        """Every process's log, each replica's start its own file: kept for a post-mortem."""
        path = self.folder / "logs"
        path.mkdir(exist_ok=True)
        return path

    @property
    def gateway_urls(self) -> list[str]:
        return [f"http://127.0.0.1:{slot.port}" for slot in self.gateways]

    @property
    def cluster(self) -> bool:
        return isinstance(self.redis, ClusterServers)

    def _common(self) -> dict[str, str]:
        return {"REDIS_URL": self.redis.url, "REDIS_CLUSTER": str(self.cluster).lower()}

    def redis_client(self) -> RedisClient:
        return create_redis(ServiceSettings(REDIS_URL=self.redis.url, REDIS_CLUSTER=self.cluster))

    async def start_worker(self, slot: Slot) -> None:
        assert self.balancer is not None
        slot.starts += 1
        env = {
            **self._common(),
            "POLICY_URL": f"{self.policy}/v1",
            "SEARCH_URL": self.balancer.url,
            "ORCH_VISIBILITY_TIMEOUT_S": str(VISIBILITY_TIMEOUT_S),
            "ORCH_HEARTBEAT_S": "0.5",
            "ORCH_DRAIN_TIMEOUT_S": "5",
            "POLICY_TIMEOUT_S": str(POLICY_TIMEOUT_S),
            "POLICY_BACKOFF_S": "0.2",
            "ORCH_WORKER_NAME": f"{slot.name}-{slot.starts}",
        }
        # A replacement worker is a new pod: a new name, a new port.
        slot.port = free_port()
        slot.process, _ = await asyncio.to_thread(start_worker, env, slot.port, self.logs)

    async def start_adapter(self, slot: Slot) -> None:
        assert self.public is not None
        slot.starts += 1
        env = {
            **self._common(),
            "SEARCH_BACKEND": "serpapi",
            "SERPAPI_API_KEY": FAKE_SERPAPI_KEY,
            "SERPAPI_BASE_URL": self.fake_serpapi,
            "SERPAPI_TIMEOUT_S": "1.5",
            "SERPAPI_BACKOFF_S": "0.05",
            "SERPAPI_BACKOFF_MAX_S": "1",
            "SEARCH_MAX_INFLIGHT": str(SEARCH_CAP),
            "SEARCH_URL_SIGNING_KEY": "chaos-signing-key",
            # SerpAPI fetches the crops from the public Service: any replica's listener.
            "SEARCH_PUBLIC_PORT": str(slot.public_port),
            "PUBLIC_BASE_URL": self.public.url,
        }
        slot.process, _ = await asyncio.to_thread(start_search_adapter, env, slot.port, self.logs)

    async def start_gateway(self, slot: Slot) -> None:
        slot.starts += 1
        env = {
            **self._common(),
            "HYPEREYES_API_KEYS": digest(API_KEY),
            "GATEWAY_RATE_LIMIT_RPM": "100000",
            "GATEWAY_MAX_CONCURRENT_RUNS": "100000",
        }
        slot.process, _ = await asyncio.to_thread(start_gateway, env, slot.port, self.logs)

    async def start_redis(self) -> None:
        await asyncio.to_thread(self.redis.start)

    async def kill_redis(self) -> None:
        """Redis crashes: on a cluster, the node the queue is on."""
        if isinstance(self.redis, ClusterServers):
            await asyncio.to_thread(self.redis.kill, self.redis.node_of(STREAM))
        else:
            await asyncio.to_thread(self.redis.kill)

    def stop(self) -> None:
        for slot in [*self.gateways, *self.workers, *self.adapters]:
            if slot.process is not None:
                slot.process.stop()
        for proc in reversed(self._others):
            proc.stop()
        self.redis.stop()

    async def set_policy_faults(self, **faults: float) -> None:
        async with httpx.AsyncClient() as client:
            control = f"{self.policy}/_control/faults"
            response = await client.put(control, json=faults, headers=SERVICE_AUTH)
            response.raise_for_status()

    async def serpapi_stats(self) -> dict[str, object]:
        async with httpx.AsyncClient() as client:
            stats: dict[str, object] = (
                await client.get(f"{self.fake_serpapi}/_control/stats")
            ).json()
            return stats


@contextlib.asynccontextmanager
async def chaos_stack(folder: Path, seed: int, *, cluster: bool) -> AsyncIterator[ChaosStack]:
    """The stack on one Redis, or on a 3-primary Redis Cluster."""
    logs = folder / "logs"  # Redis's too: what it says of its append-only file at a crash
    logs.mkdir(exist_ok=True)
    redis = (
        ClusterServers(folder / "redis", log_dir=logs)
        if cluster
        else RedisServer(folder / "redis", log_dir=logs)
    )
    stack = ChaosStack(folder, redis)
    try:
        await stack.start_redis()
        fake, stack.fake_serpapi = await asyncio.to_thread(start_fake_serpapi, None, 0, stack.logs)
        stack._others.append(fake)
        async with httpx.AsyncClient() as client:
            response = await client.post(
                f"{stack.fake_serpapi}/_control/config", json=SERPAPI_FAULTS
            )
            response.raise_for_status()
        sim_env = {
            "SIM_CONTROL": "true",
            "SIM_REQUEST_LOG": str(stack.request_log),
            "SIM_TTFT_MS": str(TTFT_MS),
            "SIM_JITTER": "0.5",
            "SIM_SEED": str(seed),
        }
        sim, stack.policy = await asyncio.to_thread(start_policy_sim, sim_env, None, stack.logs)
        stack._others.append(sim)
        ports = free_ports(2 * ADAPTERS)  # all different: each adapter listens on two
        stack.adapters = [
            Slot(f"adapter-{i + 1}", ports[2 * i], ports[2 * i + 1]) for i in range(ADAPTERS)
        ]
        stack.balancer = Balancer([slot.port for slot in stack.adapters])
        stack.public = Balancer([slot.public_port for slot in stack.adapters])
        with stack.balancer.running(), stack.public.running():
            await asyncio.gather(*(stack.start_adapter(slot) for slot in stack.adapters))
            stack.workers = [Slot(f"worker-{i + 1}", 0) for i in range(WORKERS)]
            await asyncio.gather(*(stack.start_worker(slot) for slot in stack.workers))
            stack.gateways = [Slot(f"gateway-{i + 1}", free_port()) for i in range(GATEWAYS)]
            await asyncio.gather(*(stack.start_gateway(slot) for slot in stack.gateways))
            yield stack
    finally:
        stack.stop()
