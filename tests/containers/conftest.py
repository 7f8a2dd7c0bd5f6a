"""The container tier (`make test-containers`): our images built and run on a real Docker
engine. The engine, Debian's docker.io, is started by tests/containers/run.sh when none
answers; here it must answer."""

from collections.abc import Iterator

import docker
import pytest
from docker.errors import DockerException

from tests.containers.compose import BuildFailed, project

pytestmark = pytest.mark.containers

SIZES: dict[str, int] = {}
"""Each built image's size in bytes, reported at the end of the run."""


@pytest.fixture(scope="session")
def engine() -> Iterator[docker.DockerClient]:
    try:
        client = docker.from_env(timeout=120)
        client.ping()
    except DockerException as error:
        pytest.fail(f"no Docker engine answers ({error}); `make test-containers` starts one")
    yield client
    client.close()


@pytest.fixture(scope="session")
def images(engine: docker.DockerClient) -> dict[str, str]:
    """Every image docker-compose.yml builds, by service, built on the local base."""
    try:
        built = project("hx-build").build()
    except BuildFailed as failed:
        message = str(failed)
    else:
        for tag in built.values():
            SIZES[tag] = int(engine.images.get(tag).attrs["Size"])
        return built
    pytest.fail(message, pytrace=False)  # outside the handler: no chained traceback


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if not SIZES:
        return
    terminalreporter.section("image sizes")
    for tag, size in sorted(SIZES.items()):
        terminalreporter.write_line(f"{tag:<36} {size / 1e6:8.1f} MB")
