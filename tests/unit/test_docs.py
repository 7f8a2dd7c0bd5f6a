"""The documentation stays true: each service's page in `docs/` names every setting and
every metric of that service, `docs/configuration.md` every setting they share, and every
relative link of the README and of `docs/` leads to a file (and heading) that exists."""

import re
from pathlib import Path
from types import ModuleType

import pytest
from prometheus_client import REGISTRY
from prometheus_client.metrics import MetricWrapperBase

from hypereyes.settings import ServiceSettings
from hypereyes_gateway import metrics as gateway_metrics
from hypereyes_gateway.settings import GatewaySettings
from hypereyes_orchestrator import metrics as orchestrator_metrics
from hypereyes_orchestrator.settings import OrchestratorSettings
from hypereyes_policy_sim import metrics as sim_metrics
from hypereyes_policy_sim.settings import SimSettings
from hypereyes_search import metrics as search_metrics
from hypereyes_search.settings import SearchSettings

ROOT = Path(__file__).parents[2]
README = ROOT / "README.md"
LAYOUT = ROOT / "docs" / "layout.md"
DOCS = ROOT / "docs"
PAGES = sorted(DOCS.glob("*.md"))
SERVICES: list[tuple[type[ServiceSettings], ModuleType, str]] = [
    (GatewaySettings, gateway_metrics, "gateway.md"),
    (OrchestratorSettings, orchestrator_metrics, "orchestrator.md"),
    (SearchSettings, search_metrics, "search.md"),
    (SimSettings, sim_metrics, "policy-sim.md"),
]
SHARED = set(ServiceSettings.model_fields)


def _page(name: str) -> str:
    return (DOCS / name).read_text()


def _row(name: str) -> str:
    """A table row that documents `name`."""
    return f"| `{name}` |"


def test_every_shared_setting_is_in_the_configuration_page() -> None:
    text = _page("configuration.md")
    missing = [name for name in ServiceSettings.model_fields if _row(name) not in text]
    assert missing == []


@pytest.mark.parametrize(
    ("settings", "page"), [(s, p) for s, _, p in SERVICES], ids=[p for _, _, p in SERVICES]
)
def test_every_setting_is_in_its_services_page(settings: type[ServiceSettings], page: str) -> None:
    own = [name for name in settings.model_fields if name not in SHARED]
    assert own
    text = _page(page)
    missing = [name for name in own if _row(name) not in text]
    assert missing == []


def _metric_names(module: ModuleType) -> set[str]:
    """The exported names of the metrics a module defines (counters with `_total`)."""
    return {
        metric.name + ("_total" if metric.type == "counter" else "")
        for value in vars(module).values()
        if isinstance(value, MetricWrapperBase)
        for metric in value.describe()
    }


@pytest.mark.parametrize(
    ("module", "page"), [(m, p) for _, m, p in SERVICES], ids=[p for _, _, p in SERVICES]
)
def test_every_metric_is_in_its_services_page(module: ModuleType, page: str) -> None:
    names = _metric_names(module)
    assert names
    text = _page(page)
    missing = sorted(name for name in names if _row(name) not in text)
    assert missing == []


def test_every_exported_metric_is_in_a_services_page() -> None:
    """Also the metrics defined outside the services' `metrics` modules."""
    exported = {
        metric.name + ("_total" if metric.type == "counter" else "")
        for metric in REGISTRY.collect()
        if metric.name.startswith(("hypereyes_", "vllm:"))
    }
    text = "".join(_page(page) for _, _, page in SERVICES)
    missing = sorted(name for name in exported if _row(name) not in text)
    assert missing == []
    assert len(exported) > 40


_FENCE = re.compile(r"^```.*?^```", re.S | re.M)
_CODE = re.compile(r"`[^`\n]*`")
_LINK = re.compile(r"\[[^\]\n]*\]\(([^)\s]+)\)")
_HEADING = re.compile(r"^#{1,6} +(.+?) *#* *$", re.M)


def _prose(path: Path) -> str:
    """A Markdown file without its code blocks."""
    return _FENCE.sub("", path.read_text())


def _links(path: Path) -> list[str]:
    return [
        target
        for target in _LINK.findall(_CODE.sub("", _prose(path)))
        if not re.match(r"[a-z]+:", target)
    ]


def _anchors(path: Path) -> set[str]:
    """The ids GitHub gives a page's headings."""
    anchors: set[str] = set()
    for heading in _HEADING.findall(_prose(path)):
        slug = re.sub(r"[^\w\- ]", "", heading.replace("`", "").lower()).replace(" ", "-")
        n, unique = 0, slug
        while unique in anchors:
            n += 1
            unique = f"{slug}-{n}"
        anchors.add(unique)
    return anchors


def _resolve(source: Path, target: str) -> tuple[Path, str]:
    path, _, anchor = target.partition("#")
    return ((source.parent / path).resolve() if path else source), anchor


def _leads_somewhere(source: Path, target: str) -> bool:
    path, anchor = _resolve(source, target)
    if not path.is_relative_to(ROOT) or not path.exists():
        return False
    return not anchor or path.suffix != ".md" or anchor in _anchors(path)


@pytest.mark.parametrize("doc", [README, *PAGES], ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_leads_to_a_file_in_the_repository(doc: Path) -> None:
    broken = [target for target in _links(doc) if not _leads_somewhere(doc, target)]
    assert broken == []


def test_every_docs_page_is_linked_from_the_readme() -> None:
    assert PAGES
    linked = {_resolve(README, target)[0] for target in _links(README)}
    assert [page.name for page in PAGES if page.resolve() not in linked] == []


PACKAGES = {
    "hypereyes_api": ROOT / "api" / "src" / "hypereyes_api",
    "hypereyes_cli": ROOT / "cli" / "src" / "hypereyes_cli",
    "hypereyes_eval": ROOT / "eval" / "src" / "hypereyes_eval",
    "hypereyes_gateway": ROOT / "gateway" / "src" / "hypereyes_gateway",
    "hypereyes_harness": ROOT / "harness" / "src" / "hypereyes_harness",
    "hypereyes_orchestrator": ROOT / "services" / "orchestrator" / "src" / "hypereyes_orchestrator",
    "hypereyes_search": ROOT / "tool-adapters" / "search" / "src" / "hypereyes_search",
    "hypereyes_policy_sim": ROOT / "services" / "policy-sim" / "src" / "hypereyes_policy_sim",
    "hypereyes": ROOT / "services" / "hypereyes" / "src" / "hypereyes",
}


def _layout() -> dict[str, set[str]]:
    """The layout table (docs/layout.md): per package, the modules its rows name."""
    named: dict[str, set[str]] = {}
    package = None
    for line in LAYOUT.read_text().splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) != 3:
            continue
        bold = re.fullmatch(r"\*\*`(\w+)`\*\*", cells[1])
        if bold:
            package = bold.group(1)
            named[package] = set()
        elif package is not None and not cells[0]:
            named[package].update(re.findall(r"`([\w/]+)`", cells[1]))
        else:
            package = None
    return named


@pytest.mark.parametrize("package", sorted(PACKAGES))
def test_the_layout_names_every_module(package: str) -> None:
    src = PACKAGES[package]
    modules = {
        p.relative_to(src).with_suffix("").as_posix()
        for p in src.rglob("*.py")
        if p.name not in ("__init__.py", "__main__.py")
    }
    assert modules, package
    assert sorted(modules - _layout().get(package, set())) == []


def test_the_readme_is_short_and_names_only_documents_the_repository_has() -> None:
    """A newcomer's first page: at most 300 lines (the detail is in docs/), and every
    document it names (`….md`, `….tex`), linked or not, is in the repository (but what
    its commands write, in `results/`)."""
    text = README.read_text()
    assert len(text.splitlines()) <= 300
    named = set(re.findall(r"`([\w./-]+\.(?:md|tex))`", text))
    named |= {target for target in _links(README) if target.endswith((".md", ".tex"))}
    written = {name for name in named if name.startswith("results/")}
    assert sorted(name for name in named - written if not (ROOT / name).exists()) == []
