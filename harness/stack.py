"""The whole stack as real processes, for end-to-end tests and the gateway benchmark:
a private Redis, the search adapter (demo corpus), policy-sim, a worker and the gateway,
plus a local HTTP server of the demo images (image URLs)."""

import contextlib
import functools
import http.server
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field

from harness.procs import (
    ROOT,
    TEARDOWN_GRACE_S,
    start_all,
    start_gateway,
    start_policy_sim,
    start_search_adapter,
    start_worker,
)
from hypereyes_cli.supervisor import Process, free_port, free_ports, redis_server, stop_all
from hypereyes_gateway.auth import digest, key_id

KEYS = ("hx-test-key-one", "hx-test-key-two", "hx-test-key-three")


@dataclass
class Stack:
    redis_url: str
    gateway: str
    images: str
    """Base URL of the demo images, by a host name the gateway allows (`localhost`)."""
    images_port: int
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
    common = common_env or {}
    with _redis(redis) as redis_url, image_server() as images_port:
        # Every port picked first, so that each service is told where the others are and
        # all start at once: a stack is up in the time of its slowest service, not the sum.
        adapter_port, public_port, sim_port, worker_port, gateway_port = free_ports(5)
        adapter_url = f"http://127.0.0.1:{adapter_port}"
        adapter = {
            "REDIS_URL": redis_url,
            "SEARCH_PUBLIC_PORT": str(public_port),
            **common,
            **(adapter_env or {}),
        }
        starts = [functools.partial(start_search_adapter, adapter, adapter_port)]
        if policy_url is None:
            policy_url = f"http://127.0.0.1:{sim_port}/v1"
            sim = {**common, **(sim_env or {})}
            starts.append(functools.partial(start_policy_sim, sim, sim_port))
        worker = {
            "REDIS_URL": redis_url,
            "POLICY_URL": policy_url,
            "SEARCH_URL": adapter_url,
            "ORCH_HEARTBEAT_S": "0.2",
            **common,
            **(worker_env or {}),
        }
        gateway = {
            "REDIS_URL": redis_url,
            "HYPEREYES_API_KEYS": ",".join(digest(k) for k in KEYS),
            "GATEWAY_URL_ALLOWLIST": "localhost",
            **common,
            **{k: str(v) for k, v in gateway_env.items()},
        }
        starts.append(functools.partial(start_worker, worker, worker_port))
        starts.append(functools.partial(start_gateway, gateway, gateway_port))
        started = start_all(starts)
        procs = [proc for proc, _ in started]
        try:
            yield Stack(
                redis_url,
                started[-1][1],
                f"http://localhost:{images_port}",
                images_port,
                procs=procs,
            )
        finally:
            stop_all(procs, TEARDOWN_GRACE_S)


@contextlib.contextmanager
def _redis(url: str | None) -> Iterator[str]:
    if url is not None:
        yield url
        return
    with redis_server() as started:
        yield started
