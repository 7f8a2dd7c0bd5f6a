"""The README's configuration tables name every setting, so the documentation stays true."""

from pathlib import Path

import pytest

from hypereyes.settings import ServiceSettings
from hypereyes_gateway.settings import GatewaySettings
from hypereyes_orchestrator.settings import OrchestratorSettings
from hypereyes_policy_sim.settings import SimSettings
from hypereyes_search.settings import SearchSettings

README = (Path(__file__).parents[2] / "README.md").read_text()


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
