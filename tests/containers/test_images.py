"""The images run as the services they are, started with the Docker SDK: Redis, the search
adapter (the demo corpus), policy-sim, two orchestrator workers and the gateway, each a
container on the host's network at a free port of 127.0.0.1, with the user, the read-only
root, the command and the health check that Compose gives it (the merged
docker-compose.yml + docker-compose.hostnet.yml). An ask goes through them; a worker's
container is killed mid-run and the other finishes the run."""

import hashlib
import json
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import docker
import httpx
import pytest
from docker.models.containers import Container

from hypereyes_harness.supervisor import free_port, wait_until
from tests.containers.compose import HEADERS, ask, base_image, ca_bundle, port_variables, project
from tests.containers.inside import run_in
from tests.sse import frames

pytestmark = pytest.mark.containers

HEALTHY_WITHIN_S = 120
WORKERS = ("worker-a", "worker-b")
# Only the search adapter's server extra imports these; the gateway's image must not hold them.
SEARCH_SERVER_MODULES = ("bm25s", "Stemmer", "imagehash", "numpy")


@dataclass
class Stack:
    containers: dict[str, Container]
    gateway: str

    def logs(self) -> str:
        return "\n".join(
            f"--- {name}\n{c.logs(tail=30).decode(errors='replace')}"
            for name, c in self.containers.items()
        )


def _ns(duration: str) -> int:
    """A Go duration as Compose writes it ("10s", "1m30s", "500ms") in nanoseconds."""
    units = {"h": 3600e9, "m": 60e9, "s": 1e9, "ms": 1e6}
    return int(sum(float(n) * units[u] for n, u in re.findall(r"([\d.]+)(ms|h|m|s)", duration)))


def _healthcheck(service: dict[str, Any]) -> dict[str, Any]:
    check = service["healthcheck"]
    return {
        # Compose's config escapes `$` as `$$`; the engine takes the command as the shell sees it.
        "test": [part.replace("$$", "$") for part in check["test"]],
        **{key: _ns(check[key]) for key in ("interval", "timeout", "start_period") if key in check},
        "retries": check.get("retries", 3),
    }


def _run(
    engine: docker.DockerClient,
    prefix: str,
    name: str,
    service: dict[str, Any],
    **env: str,
) -> Container:
    """One container of `service` as Compose would start it: its named volumes are the
    test's own (`prefix`-name, removed with the stack)."""
    volumes = {
        v["source"] if v["type"] == "bind" else f"{prefix}-{v['source']}": {
            "bind": v["target"],
            "mode": "ro" if v.get("read_only") else "rw",
        }
        for v in service.get("volumes", [])
    }
    environment = {k: v for k, v in service.get("environment", {}).items() if v is not None}
    return engine.containers.run(
        service["image"],
        name=f"{prefix}-{name}",
        detach=True,
        network_mode="host",
        user=service.get("user"),
        read_only=service.get("read_only", False),
        tmpfs={path: "" for path in service.get("tmpfs", [])},
        volumes=volumes,
        entrypoint=service.get("entrypoint"),
        command=service.get("command"),
        environment={**environment, **env},
        healthcheck=_healthcheck(service),
        labels={"hypereyes.test": prefix},
    )


def _healthy(container: Container) -> bool:
    """Whether its health check passes now; a container that exited fails the wait."""
    container.reload()
    state = container.attrs["State"]
    if state["Status"] == "exited":
        log = container.logs(tail=30).decode(errors="replace")
        raise AssertionError(f"{container.name} exited ({state['ExitCode']}):\n{log}")
    return bool(state.get("Health", {}).get("Status") == "healthy")


def _wait_healthy(containers: list[Container]) -> None:
    names = ", ".join(c.name or "" for c in containers)
    wait_until(
        lambda: all([_healthy(c) for c in containers]),  # each checked, for one that exited
        timeout_s=HEALTHY_WITHIN_S,
        what=f"{names} healthy by their health checks",
        interval_s=0.5,
    )


@pytest.fixture(scope="module")
def stack(engine: docker.DockerClient, images: dict[str, str]) -> Iterator[Stack]:
    ports = port_variables()
    compose = project("hx-sdk", **ports)
    services = compose.config()["services"]
    started: dict[str, Container] = {}
    try:
        for name in ("redis", "search-adapter", "policy-sim"):
            # Each policy call takes 0.7 s, so a run lasts turns enough to kill a worker in.
            sim = {"SIM_TTFT_MS": "700"} if name == "policy-sim" else {}
            started[name] = _run(engine, compose.project, name, services[name], **sim)
        _wait_healthy(list(started.values()))
        for worker in WORKERS:
            # A dead worker's run is taken over 3 s after its last heartbeat.
            own = {
                "ORCH_WORKER_NAME": worker,
                "ORCH_HEARTBEAT_S": "0.5",
                "ORCH_VISIBILITY_TIMEOUT_S": "3",
            }
            if worker != WORKERS[0]:
                own["PORT"] = str(free_port())  # both on the host's network
            started[worker] = _run(engine, compose.project, worker, services["orchestrator"], **own)
        _wait_healthy([started[w] for w in WORKERS])
        started["gateway"] = _run(engine, compose.project, "gateway", services["gateway"])
        _wait_healthy([started["gateway"]])
        running = Stack(started, f"http://127.0.0.1:{ports['GATEWAY_PORT']}")
        yield running
    finally:
        for container in started.values():
            container.remove(force=True)
        for volume in engine.volumes.list(filters={"name": compose.project}):
            volume.remove()


def test_an_ask_through_the_containers_completes_with_its_searches(stack: Stack) -> None:
    answer = httpx.post(f"{stack.gateway}/v1/ask", json=ask(), headers=HEADERS, timeout=120)
    assert answer.status_code == 200, answer.text + stack.logs()
    body = answer.json()
    assert body["status"] == "completed" and body["answer"], body
    assert body["tool_rounds"] >= 1 and body["tool_invocations"] > 0, body


async def test_a_run_whose_worker_container_is_killed_completes_on_the_other(
    stack: Stack,
) -> None:
    started: list[dict[str, Any]] = []
    finished: dict[str, Any] = {}
    killed = ""
    async with httpx.AsyncClient(timeout=120, headers=HEADERS) as http:
        request = http.stream("POST", f"{stack.gateway}/v1/ask", json=ask(stream=True))
        async with request as response:
            assert response.status_code == 200
            async for event, _, data in frames(response):
                if event == "run.started":
                    started.append(json.loads(data))
                if event == "tool.finished" and not killed:
                    killed = started[-1]["worker"]
                    stack.containers[killed].kill(signal="SIGKILL")  # no clean-up at all
                if event == "run.finished":
                    finished = json.loads(data)
                    break
    assert killed in WORKERS and finished["status"] == "completed", finished
    assert [s["attempt"] for s in started] == [1, 2], started
    assert started[1]["worker"] != killed and started[1]["turn"] >= 1
    stack.containers[killed].reload()
    assert stack.containers[killed].attrs["State"]["ExitCode"] == 137


def test_every_container_runs_as_its_image_user_on_a_read_only_root(
    stack: Stack, engine: docker.DockerClient
) -> None:
    for name, container in stack.containers.items():
        container.reload()
        if container.status != "running":
            continue  # the worker the test above killed
        image_user = engine.images.get(container.attrs["Config"]["Image"]).attrs["Config"]["User"]
        declared = (container.attrs["Config"]["User"] or image_user).partition(":")[0]
        assert declared, f"{name}: its image declares no user"
        uid = run_in(container, "id", "-u")[1]
        assert uid == run_in(container, "id", "-u", declared)[1] != "0", f"{name} runs as {uid}"
        assert container.attrs["HostConfig"]["ReadonlyRootfs"], f"{name}: writable root"
        status, output = run_in(container, "touch", "/probe")
        assert status != 0 and "Read-only file system" in output, name


def test_the_gateway_image_holds_none_of_the_search_adapters_server_libraries(
    stack: Stack,
) -> None:
    probe = "import importlib.util as u, sys; print([m for m in sys.argv[1:] if u.find_spec(m)])"
    found = {
        name: run_in(stack.containers[name], "python", "-c", probe, *SEARCH_SERVER_MODULES)
        for name in ("gateway", "search-adapter")
    }
    assert found["gateway"] == (0, "[]")
    assert found["search-adapter"] == (0, str(list(SEARCH_SERVER_MODULES)))


def test_each_image_exposes_the_ports_its_service_listens_on(
    engine: docker.DockerClient, images: dict[str, str]
) -> None:
    def exposed(service: str) -> set[str]:
        return set(engine.images.get(images[service]).attrs["Config"]["ExposedPorts"])

    assert exposed("gateway") == {"8080/tcp"}
    assert exposed("orchestrator") == {"8091/tcp"}
    assert exposed("policy-sim") == {"8000/tcp"}
    assert exposed("search-adapter") == {"8090/tcp", "8089/tcp"}  # search API, public listener


def test_no_image_holds_the_build_secret(
    engine: docker.DockerClient, images: dict[str, str]
) -> None:
    """The CA bundle the builds trusted was a secret mount: no image (read as root, every
    directory) holds a copy of it that its base did not (where the host's bundle is the
    distribution's own, the base has one)."""
    bundle = Path(ca_bundle()).read_bytes()
    digest = hashlib.sha256(bundle).hexdigest()
    search = (
        "command -v find sha256sum >/dev/null || echo no-tools; "
        f"find / -xdev -type f -size {len(bundle)}c -exec sha256sum {{}} +; ls /run/secrets; true"
    )

    def copies(tag: str) -> int:
        found = engine.containers.run(
            tag, ["sh", "-c", search], user="0", network_mode="none", remove=True, stderr=True
        )
        assert isinstance(found, bytes) and b"no-tools" not in found, found
        assert b"No such file or directory" in found, f"{tag} has /run/secrets"
        return found.decode().count(digest)

    in_base = copies(base_image())
    for tag in images.values():
        assert copies(tag) == in_base, f"{tag} holds a copy of the CA bundle"
