"""The search adapter's settings: the backend follows the SerpAPI key."""

import pytest

from hypereyes_search.settings import SearchSettings


def test_a_serpapi_backend_without_a_key_is_refused() -> None:
    with pytest.raises(ValueError, match="SEARCH_BACKEND=serpapi needs SERPAPI_API_KEY"):
        SearchSettings(SEARCH_BACKEND="serpapi")


def test_the_backend_defaults_to_serpapi_only_with_a_key(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SERPAPI_API_KEY", raising=False)
    monkeypatch.delenv("SEARCH_BACKEND", raising=False)
    assert SearchSettings().backend == "local"
    monkeypatch.setenv("SERPAPI_API_KEY", "k")
    assert SearchSettings().backend == "serpapi"
