"""The stack, described once: its services, their replicas, settings and ports (`StackSpec`),
and how it runs as real processes, every service at once. `hypereyes up`, the tests, the
benchmarks, the load tests and the reliability campaign each describe theirs with it.

`stack()` is the tests' and benchmarks' own: a private Redis, the search adapter (demo
corpus), policy-sim, a worker and the gateway, plus a local HTTP server of the demo images
(image URLs)."""

import contextlib
import dataclasses
import functools
import http.server
import threading
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from hypereyes_gateway.auth import digest, key_id
from hypereyes_harness.procs import (
    GATEWAY,
    MODULES,
    POLICY,
    ROOT,
    SEARCH,
    TEARDOWN_GRACE_S,
    WORKER,
    Service,
    start_all,
)
from hypereyes_harness.supervisor import Process, free_port, free_ports, redis_server, stop_all

_READY = {SEARCH: "/readyz", POLICY: "/health", WORKER: "/readyz", GATEWAY: "/readyz"}
"""What a stack waits on for each: a gateway ready to serve (a worker alive), where a
gateway started alone (`start_gateway`) is waited on until it answers at all."""


@dataclass(frozen=True)
class Ports:
    """Where each replica listens: the number of ports is the number of replicas."""

    search: Sequence[int]
    search_public: Sequence[int]
    """Each adapter's public listener (signed images, for SerpAPI's fetches)."""
    policy: int
    workers: Sequence[int]
    gateways: Sequence[int]

    @classmethod
    def free(cls, *, adapters: int = 1, workers: int = 1, gateways: int = 1) -> "Ports":
        """Free ports of 127.0.0.1, all different."""
        ports = iter(free_ports(2 * adapters + 1 + workers + gateways))
        return cls(
            search=[next(ports) for _ in range(adapters)],
            search_public=[next(ports) for _ in range(adapters)],
            policy=next(ports),
            workers=[next(ports) for _ in range(workers)],
            gateways=[next(ports) for _ in range(gateways)],
        )


@dataclass(frozen=True)
class StackSpec:
    """The whole stack: each service's settings go on top of what wires it to the others
    (REDIS_URL, POLICY_URL, SEARCH_URL, its public listener) and of `common`."""

    redis_url: str
    ports: Ports
    host: str = "127.0.0.1"
    policy_url: str | None = None
    """A real vLLM's `…/v1`: then no policy-sim is started."""
    search_url: str | None = None
    """What the workers call the adapters by (a balancer in front of them); default the
    first adapter."""
    public_base_url: str | None = None
    """What SerpAPI fetches crops by (`PUBLIC_BASE_URL`); default each adapter's own."""
    common: Mapping[str, str] = field(default_factory=dict)
    search: Mapping[str, str] = field(default_factory=dict)
    policy: Mapping[str, str] = field(default_factory=dict)
    worker: Mapping[str, str] = field(default_factory=dict)
    gateway: Mapping[str, str] = field(default_factory=dict)

    def _url(self, port: int) -> str:
        return f"http://{self.host}:{port}"

    def _service(self, kind: str, i: int, count: int, port: int, env: Mapping[str, str]) -> Service:
        replica = None if count == 1 else i + 1
        return Service(kind, MODULES[kind], _READY[kind], port, env, self.host, replica=replica)

    @property
    def adapters(self) -> list[Service]:
        ports = list(zip(self.ports.search, self.ports.search_public, strict=True))
        services = []
        for i, (port, public) in enumerate(ports):
            env = {
                "REDIS_URL": self.redis_url,
                "SEARCH_PUBLIC_PORT": str(public),
                "PUBLIC_BASE_URL": self.public_base_url or self._url(public),
                **self.common,
                **self.search,
            }
            service = self._service(SEARCH, i, len(ports), port, env)
            services.append(dataclasses.replace(service, also=((public, "public"),)))
        return services

    @property
    def policy_sim(self) -> Service | None:
        if self.policy_url is not None:
            return None
        return self._service(POLICY, 0, 1, self.ports.policy, {**self.common, **self.policy})

    def worker_at(self, port: int, i: int = 0, count: int = 1, **env: str) -> Service:
        """A worker on `port` (a replacement is a new pod: a new port, a name of its own in
        `ORCH_WORKER_NAME`), `env` on top of its settings."""
        wiring = {
            "REDIS_URL": self.redis_url,
            "POLICY_URL": self.policy_url or f"{self._url(self.ports.policy)}/v1",
            "SEARCH_URL": self.search_url or self._url(self.ports.search[0]),
        }
        settings = {**wiring, **self.common, **self.worker, **env}
        return self._service(WORKER, i, count, port, settings)

    @property
    def workers(self) -> list[Service]:
        count = len(self.ports.workers)
        return [self.worker_at(port, i, count) for i, port in enumerate(self.ports.workers)]

    @property
    def gateways(self) -> list[Service]:
        env = {"REDIS_URL": self.redis_url, **self.common, **self.gateway}
        count = len(self.ports.gateways)
        return [
            self._service(GATEWAY, i, count, port, env)
            for i, port in enumerate(self.ports.gateways)
        ]

    def services(self) -> list[Service]:
        """Every process, in the order a deployment's dependencies go."""
        sim = self.policy_sim
        return [*self.adapters, *([sim] if sim else []), *self.workers, *self.gateways]

    @contextlib.contextmanager
    def running(
        self, *, log_dir: Path | None = None, grace_s: float = TEARDOWN_GRACE_S
    ) -> Iterator[list[Process]]:
        """Every service started at once, healthy (if one fails, the others are stopped
        and its error raised); all stopped together at the end, within `grace_s`."""
        procs = start(self.services(), log_dir)
        try:
            yield procs
        finally:
            stop_all(procs, grace_s)


def start(
    services: Sequence[Service], log_dir: Path | None = None, timeout_s: float = 30.0
) -> list[Process]:
    """The services at once, each healthy within `timeout_s`: a stack is up in the time
    of its slowest. If one fails, the others are stopped and its error raised."""
    starts = [functools.partial(_started, service, log_dir, timeout_s) for service in services]
    return [proc for proc, _ in start_all(starts)]


def _started(service: Service, log_dir: Path | None, timeout_s: float) -> tuple[Process, str]:
    return service.start(log_dir, timeout_s), service.url


KEYS = ("hx-test-key-one", "hx-test-key-two", "hx-test-key-three")


@dataclass
class Stack:
    redis_url: str
    gateway: str
    images: str
    """Base URL of the demo images, by a host name the gateway allows (`localhost`)."""
    images_port: int
    spec: StackSpec
    """What it runs: each service's URL and settings."""
    keys: tuple[str, ...] = KEYS
    procs: list[Process] = field(default_factory=list)

    def headers(self, key: int = 0) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.keys[key]}"}

    def key_id(self, key: int = 0) -> str:
        """The id the gateway knows the key by (in its Redis keys)."""
        return key_id(self.keys[key])


class _Images(http.server.SimpleHTTPRequestHandler):
    def do_GET(self) -> None:
        if self.path.startswith("/to-loopback"):  # a redirect to an address not allowed
            self.send_response(302)
            port = self.headers.get("Host", "").rpartition(":")[2]
            self.send_header("Location", f"http://127.0.0.1:{port}/two_people.jpg")
            self.end_headers()
            return
        if self.path.startswith("/to-bad-punycode"):  # a redirect to a malformed IDNA host
            self.send_response(302)
            self.send_header("Location", "http://xn--/two_people.jpg")
            self.end_headers()
            return
        super().do_GET()

    def log_message(self, format: str, *args: object) -> None:
        return None


@contextlib.contextmanager
def image_server() -> Iterator[int]:
    port = free_port()
    handler = functools.partial(_Images, directory=str(ROOT / "demo"))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", port), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield port
    finally:
        server.shutdown()
        server.server_close()


@contextlib.contextmanager
def stack(
    *,
    sim_env: dict[str, str] | None = None,
    worker_env: dict[str, str] | None = None,
    adapter_env: dict[str, str] | None = None,
    common_env: dict[str, str] | None = None,
    policy_url: str | None = None,
    redis: str | None = None,
    **gateway_env: str | int | float,
) -> Iterator[Stack]:
    """`common_env` goes to every service; the others to one each (the gateway's as
    keyword arguments). With `policy_url` (a real vLLM), no policy-sim is started; with
    `redis` (the URL of one the test started: with a password, over TLS), no private Redis."""
    with _redis(redis) as redis_url, image_server() as images_port:
        spec = StackSpec(
            redis_url,
            Ports.free(),
            policy_url=policy_url,
            common=common_env or {},
            search=adapter_env or {},
            policy=sim_env or {},
            worker={"ORCH_HEARTBEAT_S": "0.2", **(worker_env or {})},
            gateway={
                "HYPEREYES_API_KEYS": ",".join(digest(k) for k in KEYS),
                "GATEWAY_URL_ALLOWLIST": "localhost",
                **{k: str(v) for k, v in gateway_env.items()},
            },
        )
        with spec.running() as procs:
            yield Stack(
                redis_url,
                spec.gateways[0].url,
                f"http://localhost:{images_port}",
                images_port,
                spec,
                procs=procs,
            )


@contextlib.contextmanager
def _redis(url: str | None) -> Iterator[str]:
    if url is not None:
        yield url
        return
    with redis_server() as started:
        yield started
