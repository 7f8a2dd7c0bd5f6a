"""Docker Compose, the real one (v2: `.tools/bin/docker-compose` from `make compose`, or
the binary HYPEREYES_COMPOSE names), over docker-compose.yml and its host-network
override: the container tier builds every image with it and runs the `sim` profile with
it.

Building goes through Compose so that docker-compose.yml stays the one list of images and
their build args; a failed build is reported as the image and the step that failed, read
off BuildKit's plain log.
"""

import base64
import functools
import json
import os
import re
import secrets
import ssl
import subprocess
from dataclasses import dataclass, field
from typing import Any

from demo.mosaics import HERE, MOSAICS
from hypereyes_gateway.auth import digest
from hypereyes_harness.procs import ROOT, SERVICE_TOKEN
from hypereyes_harness.supervisor import free_ports

FILES = ("docker-compose.yml", "docker-compose.hostnet.yml")
BINARY = os.environ.get("HYPEREYES_COMPOSE", str(ROOT / ".tools/bin/docker-compose"))
API_KEY = "hx-container-key"
HEADERS = {"Authorization": f"Bearer {API_KEY}"}
PORTS = (
    "REDIS_PORT",
    "GATEWAY_PORT",
    "ORCHESTRATOR_PORT",
    "POLICY_PORT",
    "SEARCH_PORT",
    "SEARCH_PUBLIC_PORT",
)
"""docker-compose.hostnet.yml's port variables: where each service listens on 127.0.0.1."""
BUILD_TIMEOUT_S = 900


class BuildFailed(Exception):
    """An image did not build: which one, at which step, and what the step printed."""


@dataclass
class Compose:
    """One Compose project over docker-compose.yml + docker-compose.hostnet.yml: the
    secrets the file requires, the local base image and the host's ports in `env`."""

    project: str
    env: dict[str, str] = field(default_factory=dict)
    files: tuple[str, ...] = FILES
    """The Compose files, in order: relative to the repository, or absolute."""

    def run(self, *args: str, timeout_s: float = 300) -> subprocess.CompletedProcess[str]:
        files = [arg for name in self.files for arg in ("-f", str(ROOT / name))]
        argv = [BINARY, "--project-name", self.project, *files, *args]
        return subprocess.run(
            argv,
            check=False,
            cwd=ROOT,
            env={**os.environ, **self.env},
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )

    def config(self) -> dict[str, Any]:
        result = self.run("config", "--format", "json")
        if result.returncode:
            raise RuntimeError(f"docker compose config failed: {result.stderr.strip()}")
        config: dict[str, Any] = json.loads(result.stdout)
        return config

    def built_images(self) -> dict[str, str]:
        """The image each service that Compose builds is tagged with, by service."""
        services = self.config()["services"]
        return {name: s["image"] for name, s in services.items() if "build" in s}

    def build(self, *services: str) -> dict[str, str]:
        """Build the services' images, every one's by default (BuildKit's cache makes an
        unchanged one take a second)."""
        images = self.built_images()
        result = self.run("--progress", "plain", "build", *services, timeout_s=BUILD_TIMEOUT_S)
        if result.returncode:
            raise BuildFailed(failure(result.stdout + result.stderr, images))
        return images


def failure(log: str, images: dict[str, str]) -> str:
    """What BuildKit's plain log says of the first failed step: its block is
    `------` / ` > [service stage n/m] STEP:` / the step's last output / `------`."""
    block = re.search(r"^------\n > \[(\S+) ([^\]]*)\] (.*?):\n(.*?)^------", log, re.M | re.S)
    reason = next(iter(re.findall(r"^(?:failed to solve|ERROR|error):? (.+)$", log, re.M)), "")
    if block is None:
        tail = "\n".join(log.strip().splitlines()[-15:])
        return f"docker compose build failed (no step named in its log):\n{tail}"
    service, stage, step, output = block.groups()
    image = images.get(service, service)
    lines = "\n".join("    " + line for line in output.strip().splitlines()[-12:])
    return (
        f"image {image} (service {service}) failed to build at step [{stage}] {step}\n"
        f"  {reason}\n{lines}"
    )


@functools.cache
def ca_bundle() -> str:
    """The CA bundle the builds trust: HYPEREYES_CA_BUNDLE, else pip's (`pip config`),
    else the one Python's ssl module reads."""
    if bundle := os.environ.get("HYPEREYES_CA_BUNDLE"):
        return bundle
    pip = subprocess.run(
        ["python3", "-m", "pip", "config", "get", "global.cert"],
        check=False,
        capture_output=True,
        text=True,
    )
    if pip.returncode == 0 and pip.stdout.strip():
        return pip.stdout.strip()
    return os.environ.get("SSL_CERT_FILE") or ssl.get_default_verify_paths().openssl_cafile


@functools.cache
def base_image() -> str:
    """BASE_IMAGE, else the local base deploy/docker/base-image.sh makes (or has made)."""
    if image := os.environ.get("BASE_IMAGE"):
        return image
    made = subprocess.run(
        ["bash", str(ROOT / "deploy/docker/base-image.sh")],
        check=False,
        capture_output=True,
        text=True,
        timeout=BUILD_TIMEOUT_S,
    )
    if made.returncode:
        raise BuildFailed(f"the local base image did not build:\n{made.stderr.strip()}")
    return made.stdout.strip()


def secrets_env() -> dict[str, str]:
    """What docker-compose.yml requires of `.env`, made up for one test run."""
    return {
        "HYPEREYES_API_KEYS": digest(API_KEY),
        "HYPEREYES_SERVICE_TOKEN": SERVICE_TOKEN,
        "REDIS_PASSWORD": secrets.token_hex(16),
        "GRAFANA_ADMIN_PASSWORD": secrets.token_hex(8),
    }


def ask(stream: bool = False) -> dict[str, Any]:
    """The ask the tier sends: the first demo mosaic and its question (image searches)."""
    mosaic = MOSAICS[0]
    data = base64.b64encode((HERE / mosaic.file).read_bytes()).decode()
    return {
        "question": mosaic.question,
        "images": [{"data": f"data:image/png;base64,{data}"}],
        "options": {"stream": stream},
    }


def port_variables() -> dict[str, str]:
    """Each of `PORTS` a different free port of 127.0.0.1."""
    return {name: str(port) for name, port in zip(PORTS, free_ports(len(PORTS)), strict=True)}


def project(prefix: str, *overrides: str, **env: str) -> Compose:
    """A project of its own name, with the secrets, the base image and the CA bundle; the
    `overrides` are Compose files after docker-compose.hostnet.yml."""
    return Compose(
        f"{prefix}-{secrets.token_hex(3)}",
        {
            **secrets_env(),
            "BASE_IMAGE": base_image(),
            "HYPEREYES_CA_BUNDLE": ca_bundle(),
            "COMPOSE_PROFILES": "sim",
            **env,
        },
        (*FILES, *overrides),
    )
