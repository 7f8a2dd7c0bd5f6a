"""The README's tables name every setting and every metric, so the documentation stays true."""

from pathlib import Path

import pytest
from prometheus_client import REGISTRY

from hypereyes.settings import ServiceSettings
from hypereyes_gateway import metrics as gateway_metrics
from hypereyes_gateway.settings import GatewaySettings
from hypereyes_orchestrator import metrics as orchestrator_metrics
from hypereyes_orchestrator.settings import OrchestratorSettings
from hypereyes_policy_sim import metrics as sim_metrics
from hypereyes_policy_sim.settings import SimSettings
from hypereyes_search import metrics as search_metrics
from hypereyes_search.settings import SearchSettings

README = (Path(__file__).parents[2] / "README.md").read_text()
METRICS = (gateway_metrics, orchestrator_metrics, search_metrics, sim_metrics)


@pytest.mark.parametrize(
    "settings",
    [ServiceSettings, SearchSettings, SimSettings, OrchestratorSettings, GatewaySettings],
)
def test_every_setting_is_in_the_readme(settings: type[ServiceSettings]) -> None:
    missing = [name for name in settings.model_fields if f"| `{name}` |" not in README]
    assert missing == []


def test_a_serpapi_backend_without_a_key_is_refused() -> None:
    with pytest.raises(ValueError, match="SEARCH_BACKEND=serpapi needs SERPAPI_API_KEY"):
        SearchSettings(SEARCH_BACKEND="serpapi")


def test_the_backend_defaults_to_serpapi_only_with_a_key(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SERPAPI_API_KEY", raising=False)
    monkeypatch.delenv("SEARCH_BACKEND", raising=False)
    assert SearchSettings().backend == "local"
    monkeypatch.setenv("SERPAPI_API_KEY", "k")
    assert SearchSettings().backend == "serpapi"


def test_every_metric_is_in_the_readmes_catalogue() -> None:
    assert METRICS  # importing the services' metrics modules registered their metrics
    exported = {
        metric.name + ("_total" if metric.type == "counter" else "")
        for metric in REGISTRY.collect()
        if metric.name.startswith(("hypereyes_", "vllm:"))
    }
    missing = sorted(name for name in exported if f"| `{name}` |" not in README)
    assert missing == []
    assert len(exported) > 40
