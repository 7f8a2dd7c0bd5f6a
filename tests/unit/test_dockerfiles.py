"""The one Dockerfile copies paths that exist, and every image docker-compose builds from
it names a workspace member, a module that runs, and an extra that member has.

The images themselves are built and run on a real engine by the container tier
(tests/containers, `make test-containers`); these checks need none.
"""

import importlib.util
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).parents[2]
DOCKERFILE = (ROOT / "Dockerfile").read_text()
MEMBERS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["uv"]["workspace"]["members"]
PROJECTS = {
    project["name"]: project
    for project in (
        tomllib.loads((ROOT / member / "pyproject.toml").read_text())["project"]
        for member in MEMBERS
    )
}


def _built() -> dict[str, dict[str, Any]]:
    services = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    return {name: s["build"] for name, s in services.items() if "build" in s}


def test_the_dockerfile_copies_existing_paths_and_every_member() -> None:
    copied = set()
    for line in re.findall(r"^COPY (?!--from)(.+)$", DOCKERFILE, flags=re.M):
        *sources, _ = line.split()
        for source in sources:
            assert (ROOT / source).exists(), f"the Dockerfile copies missing {source}"
            copied.add(source)
    # `uv sync --frozen` needs every workspace member present, not just the one it installs.
    for needed in MEMBERS:
        assert any(needed == c or needed.startswith(c.rstrip("/") + "/") for c in copied), needed
    # Not editable: the service stage copies the environment alone, without the sources.
    assert re.search(r'uv sync --frozen --no-dev --no-editable --package "\$PACKAGE"', DOCKERFILE)
    assert "COPY --from=build /app/.venv /app/.venv" in DOCKERFILE


def test_no_member_keeps_a_dockerfile_of_its_own() -> None:
    assert [m for m in MEMBERS if (ROOT / m / "Dockerfile").exists()] == []


@pytest.mark.parametrize("service", sorted(_built()))
def test_each_built_service_names_a_member_a_runnable_module_and_its_extras(service: str) -> None:
    build = _built()[service]
    assert build["context"] == "." and build["dockerfile"] == "Dockerfile"
    args = build["args"]
    declared = set(re.findall(r"^ARG (\w+)", DOCKERFILE, flags=re.M))
    assert set(args) <= declared, f"{service}: build args the Dockerfile doesn't take"
    project = PROJECTS[args["PACKAGE"]]
    module = args["MODULE"]
    assert importlib.util.find_spec(module) is not None
    assert importlib.util.find_spec(f"{module}.__main__") is not None
    assert module.replace("_", "-") == project["name"], "the module is the member's own"
    extras = set(project.get("optional-dependencies", {}))
    assert set(filter(None, [args.get("EXTRAS")])) == extras, f"{service}: install its extras"
