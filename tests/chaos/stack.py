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

from hypereyes.redis_client import RedisClient, create_redis
from hypereyes.settings import ServiceSettings
from hypereyes_gateway.auth import digest
from hypereyes_harness.faults import SEARCH_CAP, SERPAPI_FAULTS
from hypereyes_harness.procs import SERVICE_AUTH, Service, start_fake_serpapi
from hypereyes_harness.stack import Ports, StackSpec
from hypereyes_harness.supervisor import Process, RedisServer, free_port, free_ports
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
    seed: int
    fake_serpapi: str = ""
    policy_port: int = 0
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
    def policy(self) -> str:
        return f"http://127.0.0.1:{self.policy_port}"

    @property
    def cluster(self) -> bool:
        return isinstance(self.redis, ClusterServers)

    def spec(self) -> StackSpec:
        """The campaign's stack: every replica's settings, from its slots' ports."""
        assert self.balancer is not None and self.public is not None
        return StackSpec(
            self.redis.url,
            Ports(
                search=[slot.port for slot in self.adapters],
                search_public=[slot.public_port for slot in self.adapters],
                policy=self.policy_port,
                workers=[],  # each start its own port: `start_worker`
                gateways=[slot.port for slot in self.gateways],
            ),
            search_url=self.balancer.url,
            # SerpAPI fetches the crops from the public Service: any replica's listener.
            public_base_url=self.public.url,
            common={"REDIS_CLUSTER": str(self.cluster).lower()},
            search={
                "SEARCH_BACKEND": "serpapi",
                "SERPAPI_API_KEY": FAKE_SERPAPI_KEY,
                "SERPAPI_BASE_URL": self.fake_serpapi,
                "SERPAPI_TIMEOUT_S": "1.5",
                "SERPAPI_BACKOFF_S": "0.05",
                "SERPAPI_BACKOFF_MAX_S": "1",
                "SEARCH_MAX_INFLIGHT": str(SEARCH_CAP),
                "SEARCH_URL_SIGNING_KEY": "chaos-signing-key",
            },
            policy={
                "SIM_CONTROL": "true",
                "SIM_REQUEST_LOG": str(self.request_log),
                "SIM_TTFT_MS": str(TTFT_MS),
                "SIM_JITTER": "0.5",
                "SIM_SEED": str(self.seed),
            },
            worker={
                "ORCH_VISIBILITY_TIMEOUT_S": str(VISIBILITY_TIMEOUT_S),
                "ORCH_HEARTBEAT_S": "0.5",
                "ORCH_DRAIN_TIMEOUT_S": "5",
                "POLICY_TIMEOUT_S": str(POLICY_TIMEOUT_S),
                "POLICY_BACKOFF_S": "0.2",
            },
            gateway={
                "HYPEREYES_API_KEYS": digest(API_KEY),
                "GATEWAY_RATE_LIMIT_RPM": "100000",
                "GATEWAY_MAX_CONCURRENT_RUNS": "100000",
            },
        )

    def redis_client(self) -> RedisClient:
        return create_redis(ServiceSettings(REDIS_URL=self.redis.url, REDIS_CLUSTER=self.cluster))

    async def _start(self, slot: Slot, service: Service) -> None:
        slot.starts += 1
        slot.process = await asyncio.to_thread(service.start, self.logs)

    async def start_worker(self, slot: Slot) -> None:
        # A replacement worker is a new pod: a new name, a new port.
        slot.port = free_port()
        name = f"{slot.name}-{slot.starts + 1}"
        await self._start(slot, self.spec().worker_at(slot.port, ORCH_WORKER_NAME=name))

    async def start_adapter(self, slot: Slot) -> None:
        await self._start(slot, self.spec().adapters[self.adapters.index(slot)])

    async def start_gateway(self, slot: Slot) -> None:
        await self._start(slot, self.spec().gateways[self.gateways.index(slot)])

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
    stack = ChaosStack(folder, redis, seed)
    try:
        await stack.start_redis()
        fake, stack.fake_serpapi = await asyncio.to_thread(start_fake_serpapi, None, 0, stack.logs)
        stack._others.append(fake)
        async with httpx.AsyncClient() as client:
            response = await client.post(
                f"{stack.fake_serpapi}/_control/config", json=SERPAPI_FAULTS
            )
            response.raise_for_status()
        ports = free_ports(2 * ADAPTERS + 1 + GATEWAYS)  # all different: each adapter has two
        stack.policy_port = ports.pop()
        stack.adapters = [
            Slot(f"adapter-{i + 1}", ports[2 * i], ports[2 * i + 1]) for i in range(ADAPTERS)
        ]
        stack.gateways = [
            Slot(f"gateway-{i + 1}", port) for i, port in enumerate(ports[2 * ADAPTERS :])
        ]
        stack.workers = [Slot(f"worker-{i + 1}", 0) for i in range(WORKERS)]
        stack.balancer = Balancer([slot.port for slot in stack.adapters])
        stack.public = Balancer([slot.public_port for slot in stack.adapters])
        with stack.balancer.running(), stack.public.running():
            sim = stack.spec().policy_sim
            assert sim is not None
            stack._others.append(await asyncio.to_thread(sim.start, stack.logs))
            await asyncio.gather(*(stack.start_adapter(slot) for slot in stack.adapters))
            await asyncio.gather(*(stack.start_worker(slot) for slot in stack.workers))
            await asyncio.gather(*(stack.start_gateway(slot) for slot in stack.gateways))
            yield stack
    finally:
        stack.stop()
