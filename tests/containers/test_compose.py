"""docker-compose.yml with a real Compose (v2): it parses and interpolates with `.env`'s
required secrets and refuses without them, and its `sim` profile, on the host's network
through docker-compose.hostnet.yml, starts healthy and answers an ask."""

import json
import subprocess
from collections.abc import Iterator
from pathlib import Path

import docker
import httpx
import pytest
import yaml

from hypereyes_harness.procs import ROOT
from tests.containers.compose import (
    BINARY,
    HEADERS,
    BuildFailed,
    Compose,
    ask,
    port_variables,
    project,
    secrets_env,
)
from tests.containers.inside import run_in

pytestmark = pytest.mark.containers


def _config(*args: str, **env: str) -> subprocess.CompletedProcess[str]:
    """`docker compose config` of docker-compose.yml alone, with .env.example's values."""
    argv = [BINARY, "--env-file", str(ROOT / ".env.example"), "-f", "docker-compose.yml"]
    return subprocess.run(
        [*argv, *args, "config", "--format", "json"],
        check=False,
        cwd=ROOT,
        env={"PATH": "/usr/bin:/bin", **env},
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize("profile", ["sim", "gpu"])
def test_compose_reads_the_file_with_the_required_secrets(profile: str) -> None:
    result = _config("--profile", profile, **secrets_env())
    assert result.returncode == 0, result.stderr
    services = json.loads(result.stdout)["services"]
    assert {"redis", "gateway", "orchestrator", "search-adapter"} <= set(services)
    assert ("policy-sim" in services, "vllm" in services) == (profile == "sim", profile == "gpu")
    assert services["orchestrator"]["deploy"]["replicas"] == 2
    for name in ("gateway", "orchestrator", "search-adapter", "redis"):
        assert services[name]["read_only"] is True, name


def test_compose_refuses_the_file_without_a_required_secret() -> None:
    env = secrets_env()
    del env["REDIS_PASSWORD"]
    result = _config(**env)
    assert result.returncode != 0
    assert "set REDIS_PASSWORD in .env (see .env.example)" in result.stderr


@pytest.fixture
def sim_stack(images: dict[str, str]) -> Iterator[tuple[Compose, str]]:
    ports = port_variables()
    compose = project("hx-compose", **ports)
    try:
        up = compose.run("up", "--detach", "--wait", "--wait-timeout", "180", "gateway")
        assert up.returncode == 0, up.stderr + compose.run("logs", "--tail", "30").stdout
        yield compose, f"http://127.0.0.1:{ports['GATEWAY_PORT']}"
    finally:
        compose.run("down", "--volumes", "--timeout", "10")


def test_the_sim_profile_runs_on_the_host_network_and_answers_an_ask(
    sim_stack: tuple[Compose, str], engine: docker.DockerClient
) -> None:
    compose, gateway = sim_stack
    answer = httpx.post(f"{gateway}/v1/ask", json=ask(), headers=HEADERS, timeout=120)
    assert answer.status_code == 200, answer.text
    assert answer.json()["status"] == "completed" and answer.json()["tool_invocations"] > 0
    label: dict[str, str | list[str] | bool] = {
        "label": f"com.docker.compose.project={compose.project}"
    }
    containers = engine.containers.list(filters=label)
    running = {c.labels["com.docker.compose.service"]: c for c in containers}
    assert set(running) == {"redis", "gateway", "orchestrator", "search-adapter", "policy-sim"}
    for name, container in running.items():
        assert container.attrs["HostConfig"]["ReadonlyRootfs"], name
        assert run_in(container, "id", "-u")[1] != "0", name


def test_a_broken_dockerfile_fails_the_build_naming_the_image_and_the_step(
    images: dict[str, str], tmp_path: Path
) -> None:
    dockerfile = (ROOT / "Dockerfile").read_text()
    step = "COPY --from=build /app/.venv /app/.venv\n"
    assert step in dockerfile
    failing = "RUN python3 -c \"raise SystemExit('this step is broken')\"\n"
    broken = dockerfile.replace(step, step + failing)
    (tmp_path / "Dockerfile").write_text(broken)
    override = tmp_path / "broken.yml"
    override.write_text(
        yaml.safe_dump(
            {"services": {"gateway": {"build": {"dockerfile": str(tmp_path / "Dockerfile")}}}}
        )
    )
    with pytest.raises(BuildFailed) as failed:
        project("hx-broken", str(override)).build("gateway")
    message = str(failed.value)
    assert message.startswith(f"image {images['gateway']} (service gateway) failed to build")
    assert "RUN python3 -c \"raise SystemExit('this step is broken')\"" in message
    assert "this step is broken" in message.splitlines()[-1]


def test_the_cli_image_builds_and_runs_the_hypereyes_command(
    engine: docker.DockerClient, tmp_path: Path
) -> None:
    """The `hypereyes` command as an image, as docs/operations.md builds and runs it; built
    the way docker-compose.hostnet.yml builds the services (its base, secret, network)."""
    build = {
        "context": str(ROOT),
        "network": "host",
        "args": {
            "BASE_IMAGE": "${BASE_IMAGE}",
            "PACKAGE": "hypereyes-cli",
            "MODULE": "hypereyes_cli",
        },
        "secrets": ["ca_bundle"],
    }
    cli = {"image": "hypereyes-cli:local", "build": build}
    override = tmp_path / "cli.yml"
    override.write_text(yaml.safe_dump({"services": {"cli": cli}}))
    built = project("hx-cli", str(override)).build("cli")
    helped = engine.containers.run(
        built["cli"], ["--help"], entrypoint="hypereyes", network_mode="none", remove=True
    )
    assert isinstance(helped, bytes) and b"{up,ask,eval}" in helped
