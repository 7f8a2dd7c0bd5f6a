"""Every listener's bounds on its connections, with real processes and raw sockets
(`hypereyes.connection_limits`): a request whose head or body stops coming is answered
408 and closed once its timeout passes; a slow but steady client is served; a flood of
the search adapter's public listener takes no more than its cap, and the search API on
the internal port keeps answering; caps the descriptor limit cannot hold stop the start."""

import json
import os
import resource
import select
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import ExitStack
from urllib.parse import urlsplit

import httpx
import pytest

from hypereyes.connection_limits import RESERVED_FDS, ConnectionLimits
from hypereyes_gateway.auth import digest
from hypereyes_harness.procs import PUBLIC_URLS, ROOT, SERVICE_AUTH, Processes, start_gateway
from hypereyes_harness.supervisor import free_port, wait_until
from tests.conftest import AdapterFactory

pytestmark = pytest.mark.procs  # the services as processes

KEY = "hx-listener-limits-key"
TIMEOUT_S = 1.0
SLACK_S = 3.0
"""How much later than its timeout a connection may close (a busy shared machine)."""
QUERY = {"entries": [{"text": "Hubble"}]}
SEARCH = json.dumps(QUERY).encode()


def _port(url: str) -> int:
    port = urlsplit(url).port
    assert port is not None
    return port


def _connect(port: int) -> socket.socket:
    return socket.create_connection(("127.0.0.1", port), timeout=5)


def _until_closed(sock: socket.socket, deadline: float) -> bytes:
    """What the server sends on `sock` until it closes it; fails if still open at
    `deadline` (`time.monotonic()`)."""
    received = b""
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"still open at the deadline, after {received!r}")
        sock.settimeout(left)
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            continue
        except ConnectionResetError:
            return received
        if not chunk:
            return received
        received += chunk


def _sample(metrics: str, name: str, **labels: str) -> float:
    """The value of one sample of a metric (0 when it has none yet)."""
    inside = ",".join(f'{key}="{value}"' for key, value in labels.items())
    prefix = f"{name}{{{inside}}} " if labels else f"{name} "
    for line in metrics.splitlines():
        if line.startswith(prefix):
            return float(line.removeprefix(prefix))
    return 0.0


def _head(path: str, length: int, *, auth: str) -> bytes:
    return (
        f"POST {path} HTTP/1.1\r\nHost: hypereyes\r\nAuthorization: {auth}\r\n"
        f"Content-Type: application/json\r\nContent-Length: {length}\r\n\r\n"
    ).encode()


@pytest.fixture
def gateway(request: pytest.FixtureRequest, redis_url: str, processes: Processes) -> str:
    env = {
        "REDIS_URL": redis_url,
        "HYPEREYES_API_KEYS": digest(KEY),
        "GATEWAY_WORKERS": str(request.param),
        "HTTP_HEADER_TIMEOUT_S": str(TIMEOUT_S),
        "HTTP_BODY_TIMEOUT_S": str(TIMEOUT_S),
    }
    return processes.keep(start_gateway(env))[1]


@pytest.mark.parametrize("gateway", [1, 2], ids=["one process", "two processes"], indirect=True)
def test_a_connection_that_sends_nothing_half_a_head_or_half_a_body_is_closed_in_time(
    gateway: str,
) -> None:
    port = _port(gateway)
    body = json.dumps({"question": "What is this?" + " " * 1000}).encode()[:1000]
    sends = {
        "nothing": b"",
        "half a head": b"POST /v1/ask HTTP/1.1\r\nHost: hypereyes\r\nContent-Le",
        "a head without its body": _head("/v1/ask", len(body), auth=f"Bearer {KEY}"),
        "half a body": _head("/v1/ask", len(body), auth=f"Bearer {KEY}") + body[:500],
    }
    with ExitStack() as held:
        sockets = {case: held.enter_context(_connect(port)) for case in sends}
        sent = time.monotonic()
        for case, data in sends.items():
            sockets[case].sendall(data)
        deadline = sent + TIMEOUT_S + SLACK_S
        for case, sock in sockets.items():
            answer = _until_closed(sock, deadline)
            assert answer.startswith(b"HTTP/1.1 408 Request Timeout\r\n"), (case, answer)
            assert answer.endswith(b"the request was not received in time"), (case, answer)
        assert time.monotonic() - sent >= TIMEOUT_S * 0.9  # not closed for another reason

    def counted() -> bool:
        metrics = httpx.get(f"{gateway}/metrics").text
        closed = "hypereyes_http_connections_closed_total"
        return (
            _sample(metrics, closed, listener="main", reason="header_timeout") == 2
            and _sample(metrics, closed, listener="main", reason="body_timeout") == 2
        )

    wait_until(counted, timeout_s=10, what="the four closed connections in the metrics")
    # Still serving, on a connection of its own.
    assert httpx.get(f"{gateway}/healthz").status_code == 200


@pytest.fixture
def many_descriptors() -> Iterator[None]:
    """This process may open a flood's worth of sockets: its soft limit raised to that, and
    its hard limit where lower (the suite runs as root, as CI does)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    wanted = 2 * FLOOD
    higher = hard if hard == resource.RLIM_INFINITY else max(hard, wanted)
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, wanted), higher))
    yield
    resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


INTERNAL_CAP, PUBLIC_CAP = 64, 16
ADAPTER_FDS = (
    sum(
        ConnectionLimits(name, cap, 60, 60).descriptors
        for name, cap in (("main", INTERNAL_CAP), ("public", PUBLIC_CAP))
    )
    + RESERVED_FDS
)
"""The adapter's descriptor limit in the flood: the least its caps start with."""
FLOOD = ADAPTER_FDS + 100
"""Half-open connections to its public listener: more than it may open at all."""


def _flood(port: int, held: ExitStack) -> None:
    """`FLOOD` connections to `port` that send nothing, once each has connected or failed.
    (Past a full accept queue the kernel completes a handshake with a SYN cookie and then
    drops it: the client sees a connection the server's process never does.)"""
    waiting = select.poll()
    for _ in range(FLOOD):
        sock = held.enter_context(socket.socket())
        sock.setblocking(False)
        sock.connect_ex(("127.0.0.1", port))
        waiting.register(sock, select.POLLOUT)
    pending = FLOOD
    deadline = time.monotonic() + 60
    while pending and time.monotonic() < deadline:
        for fd, _ in waiting.poll(1000):
            pending -= 1
            waiting.unregister(fd)
    assert not pending, f"{pending} connections neither connected nor failed in 60 s"


def test_a_flood_of_the_public_listener_leaves_the_search_api_answering(
    start_adapter: AdapterFactory, many_descriptors: None
) -> None:
    proc, url = start_adapter(
        HTTP_MAX_CONNECTIONS=INTERNAL_CAP,
        SEARCH_PUBLIC_MAX_CONNECTIONS=PUBLIC_CAP,
        HTTP_HEADER_TIMEOUT_S=60,  # the connections let in stay for the whole test
    )
    # As a container with a low RLIMIT_NOFILE: what the caps need, and not one more.
    resource.prlimit(proc.popen.pid, resource.RLIMIT_NOFILE, (ADAPTER_FDS, ADAPTER_FDS))
    with ExitStack() as held:
        _flood(_port(PUBLIC_URLS[url]), held)

        with httpx.Client(base_url=url, timeout=10) as http:
            assert http.get("/readyz").status_code == 200
            found = http.post("/v1/search", json=QUERY, headers=SERVICE_AUTH)
            assert found.status_code == 200, found.text
            assert found.json()["results"][0]["items"]

            def held_to_the_cap() -> bool:
                metrics = http.get("/metrics").text
                refused = _sample(
                    metrics,
                    "hypereyes_http_connections_closed_total",
                    listener="public",
                    reason="over_capacity",
                )
                held = _sample(metrics, "hypereyes_http_connections_open", listener="public")
                return refused > 0 and held == PUBLIC_CAP

            wait_until(held_to_the_cap, timeout_s=30, what="the public listener held to its cap")
            assert http.get("/readyz").status_code == 200
            # What the internal listener's cap needs is still there to open.
            in_use = len(os.listdir(f"/proc/{proc.popen.pid}/fd"))
            assert ADAPTER_FDS - in_use > INTERNAL_CAP, in_use


def test_a_slow_but_steady_client_is_served_and_its_connection_kept(
    start_adapter: AdapterFactory,
) -> None:
    _, url = start_adapter(HTTP_HEADER_TIMEOUT_S=TIMEOUT_S, HTTP_BODY_TIMEOUT_S=TIMEOUT_S)
    head = _head("/v1/search", len(SEARCH), auth=SERVICE_AUTH["Authorization"])
    with _connect(_port(url)) as sock:
        for _ in range(2):  # twice on the one connection, idle longer than a timeout between
            sock.sendall(head[:20])
            time.sleep(TIMEOUT_S * 0.4)  # the head whole within its timeout
            sock.sendall(head[20:])
            for start in range(0, len(SEARCH), 4):  # the body: longer than every timeout
                time.sleep(TIMEOUT_S * 0.4)
                sock.sendall(SEARCH[start : start + 4])
            answer = _response(sock)
            assert answer.startswith(b"HTTP/1.1 200 OK\r\n"), answer
            assert json.loads(answer.partition(b"\r\n\r\n")[2])["results"][0]["items"]
            time.sleep(TIMEOUT_S * 1.5)  # between requests: uvicorn's keep-alive, 75 s
    metrics = httpx.get(f"{url}/metrics").text
    assert "hypereyes_http_connections_closed_total{" not in metrics


def _response(sock: socket.socket) -> bytes:
    """One response with a Content-Length, read whole."""
    sock.settimeout(10)
    received = b""
    while b"\r\n\r\n" not in received:
        received += sock.recv(65536)
    head, _, body = received.partition(b"\r\n\r\n")
    (length,) = [
        int(line.partition(b":")[2])
        for line in head.split(b"\r\n")
        if line.lower().startswith(b"content-length:")
    ]
    while len(body) < length:
        body += sock.recv(65536)
    return head + b"\r\n\r\n" + body


def _low_descriptors(soft: int, hard: int) -> None:
    resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


CHECKED_CAP = 100


def test_caps_the_descriptor_limit_cannot_hold_stop_the_start() -> None:
    """Lower than the caps need: the soft limit is raised to what they need (the metrics
    say the process's); the hard limit too, and the service refuses to start."""
    # A cap small enough that what it needs fits under any host's hard limit.
    env = {**os.environ, "HTTP_MAX_CONNECTIONS": str(CHECKED_CAP)}
    needed = ConnectionLimits("main", CHECKED_CAP, 10, 30).descriptors + RESERVED_FDS
    port = free_port()
    argv = [sys.executable, "-m", "hypereyes_policy_sim", "--port", str(port)]
    refused = subprocess.run(
        argv,
        cwd=ROOT,
        env=env,
        preexec_fn=lambda: _low_descriptors(256, 256),
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert refused.returncode != 0
    assert f"need {needed} file descriptors" in refused.stderr, refused.stderr
    assert "HTTP_MAX_CONNECTIONS" in refused.stderr and "Traceback" not in refused.stderr

    raised = subprocess.Popen(
        argv,
        cwd=ROOT,
        env=env,
        preexec_fn=lambda: _low_descriptors(256, needed),  # noqa: PLW1509 (no threads here)
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:

        def serving() -> bool:
            try:
                return httpx.get(f"http://127.0.0.1:{port}/health").status_code == 200
            except httpx.HTTPError:
                return False

        wait_until(serving, timeout_s=30, what="policy-sim serving")
        metrics = httpx.get(f"http://127.0.0.1:{port}/metrics").text
        assert _sample(metrics, "process_max_fds") == needed
    finally:
        raised.terminate()
        raised.wait(timeout=30)
