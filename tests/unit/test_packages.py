"""Each workspace member installs what it imports, and no more: its image carries only its
own dependencies (the gateway none of the search adapter's index and HTTP libraries).

Read from the lock with `uv export`, the way the Dockerfile's `uv sync --package` installs.
"""

import ast
import importlib.metadata
import re
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Mapping
from functools import cache
from pathlib import Path

import pytest

pytestmark = pytest.mark.procs  # `uv export`, for what each package installs

ROOT = Path(__file__).parents[2]
WORKSPACE = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["uv"]["workspace"]
SEARCH_SERVER = {"bm25s", "pystemmer", "imagehash", "numpy"}
"""The search adapter's own: its index, its image hashes."""


def _member(path: str) -> tuple[str, list[str]]:
    """A member's distribution name and the extras its image installs."""
    project = tomllib.loads((ROOT / path / "pyproject.toml").read_text())["project"]
    return project["name"], sorted(project.get("optional-dependencies", {}))


@cache
def _installed(package: str, extras: tuple[str, ...] = ()) -> frozenset[str]:
    """Distribution names (normalised) `uv sync --package` installs for `package`."""
    uv = shutil.which("uv") or str(ROOT / ".tools" / "bin" / "uv")
    command = [uv, "export", "--frozen", "--no-dev", "--package", package, "--no-hashes"]
    command += ["--no-header", "--no-annotate"]
    for extra in extras:
        command += ["--extra", extra]
    out = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, check=True).stdout
    names = set()
    for line in out.splitlines():
        if line.startswith("-e "):
            path = line[3:].strip().removeprefix("./")
            names.add(_normal(_member(path)[0]))
        elif line and not line.startswith("#"):
            names.add(_normal(re.split(r"[=<>; \[]", line, maxsplit=1)[0]))
    return frozenset(names)


def _normal(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


@cache
def _distributions() -> Mapping[str, list[str]]:
    return importlib.metadata.packages_distributions()


def _imports(source: Path) -> set[str]:
    """Top-level modules a file imports (absolute imports only)."""
    tree = ast.parse(source.read_text())
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module.split(".")[0])
    return found - set(sys.stdlib_module_names) - {"__future__"}


@pytest.mark.parametrize("path", WORKSPACE["members"])
def test_a_member_declares_every_package_it_imports(path: str) -> None:
    package, extras = _member(path)
    installed = _installed(package, tuple(extras))
    missing = {}
    for source in (ROOT / path / "src").rglob("*.py"):
        for module in _imports(source):
            owners = {_normal(d) for d in _distributions().get(module, [module])}
            if not owners & installed:
                missing[module] = source.relative_to(ROOT).as_posix()
    assert missing == {}


@pytest.mark.parametrize("package", ["hypereyes-gateway", "hypereyes-orchestrator"])
def test_callers_of_the_search_adapter_install_its_client_not_the_adapter(package: str) -> None:
    installed = _installed(package)
    assert "hypereyes-search" in installed
    assert installed & SEARCH_SERVER == set()
    assert _installed("hypereyes-search", ("server",)) >= SEARCH_SERVER


def test_the_search_clients_modules_need_only_its_base_dependencies() -> None:
    base = _installed("hypereyes-search")
    src = ROOT / "tool-adapters" / "search" / "src" / "hypereyes_search"
    for name in ("api.py", "client.py"):
        modules = _imports(src / name) - {"hypereyes_search", "hypereyes"}
        for module in modules:
            assert {_normal(d) for d in _distributions()[module]} & base, (name, module)


def _graph() -> list[tuple[str, set[str]]]:
    """The README's package graph: each member, bottom first, and what it depends on."""
    rows = []
    for line in (ROOT / "README.md").read_text().splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if len(cells) == 2 and re.fullmatch(r"`hypereyes[\w-]*`", cells[0]):
            rows.append((cells[0].strip("`"), set(re.findall(r"`([\w-]+)`", cells[1]))))
    return rows


def _ours(path: str) -> set[str]:
    """The workspace members a member's pyproject.toml depends on."""
    project = tomllib.loads((ROOT / path / "pyproject.toml").read_text())["project"]
    names = {re.split(r"[=<>; \[]", dep, maxsplit=1)[0] for dep in project["dependencies"]}
    return {name for name in names if name.startswith("hypereyes")}


def test_the_readme_graph_is_each_members_dependencies_bottom_up() -> None:
    graph = _graph()
    declared = {_member(path)[0]: _ours(path) for path in WORKSPACE["members"]}
    assert dict(graph) == declared
    order = [name for name, _ in graph]
    for name, below in graph:  # every dependency is listed before its dependent
        assert all(order.index(dep) < order.index(name) for dep in below), name
