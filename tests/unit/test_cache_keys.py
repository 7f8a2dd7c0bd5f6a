"""Cache keys: versioned, content-addressed, and never derived from a secret."""

from typing import Any

import pytest
from pydantic import SecretStr
from redis.asyncio import Redis
from redis.crc import key_slot

from hypereyes_search.backends.serpapi import SerpApiBackend
from hypereyes_search.cache import SearchCache, normalize_query
from hypereyes_search.settings import SearchSettings


def cache(options: dict[str, Any] | None = None, backend: str = "serpapi") -> SearchCache:
    return SearchCache(
        Redis(),  # never connects: keys are computed locally
        backend=backend,
        backend_options=options or {},
        mode="normal",
        ttl_s={"text": 1, "image": 1},
    )


def test_keys_are_versioned_and_name_backend_and_kind() -> None:
    key = cache().key("text", "q", 3)
    assert key.startswith("hx:search:v1:serpapi:text:")
    assert cache().lock_key(key) == f"hx:search:v1:lock:{{{key}}}"


def test_a_key_and_its_lock_share_a_cluster_slot() -> None:
    """One script reads a result and takes its lock: on a cluster, one shard holds both."""
    for kind, namespace in (("text", None), ("image", "eval-1")):
        key = cache().key(kind, "q", 3, namespace)  # type: ignore[arg-type]
        assert key_slot(key.encode()) == key_slot(cache().lock_key(key).encode())


FULL_WIDTH_EIFFEL = "\uff45\uff49\uff46\uff46\uff45\uff4c"


@pytest.mark.parametrize(
    ("a", "b"), [("Eiffel  Tower ", "Eiffel Tower"), (FULL_WIDTH_EIFFEL, "eiffel")]
)
def test_equivalent_queries_share_a_key(a: str, b: str) -> None:
    assert cache().key("text", normalize_query(a), 3) == cache().key("text", normalize_query(b), 3)


def test_everything_that_changes_results_changes_the_key() -> None:
    base = cache().key("text", "q", 3)
    assert cache().key("text", "q", 4) != base
    assert cache().key("image", "q", 3) != base
    assert cache({"hl": "fr"}).key("text", "q", 3) != base
    assert cache(backend="local").key("text", "q", 3) != base


def test_the_serpapi_key_is_not_part_of_the_cache_key() -> None:
    def options(api_key: str) -> dict[str, Any]:
        settings = SearchSettings(SEARCH_BACKEND="serpapi", SERPAPI_API_KEY=SecretStr(api_key))
        return SerpApiBackend(settings, None, None).cache_options()  # type: ignore[arg-type]

    assert options("key-one") == options("key-two")
    assert "key-one" not in repr(options("key-one"))


def test_odd_serpapi_positions_never_give_an_out_of_range_score() -> None:
    from hypereyes_search.backends.serpapi import _items

    results = [
        {"link": "u1", "position": 0},
        {"link": "u2", "position": True},
        {"link": "u3", "position": -4},
        {"link": "u4", "position": "x"},
        "junk",
        {},
    ]
    items = _items(results, 10, ("snippet",))
    assert [i.url for i in items] == ["u1", "u2", "u3", "u4"]
    assert [i.score for i in items] == [1.0, 0.9, 0.8, 0.7]  # their rank instead


def test_a_small_jpeg_goes_upstream_as_received_and_anything_else_is_thumbnailed() -> None:
    import io

    import pytest
    from PIL import Image

    from hypereyes.images import ImageError, peek_image
    from hypereyes_search.backends.base import ImageQuery

    def encoded(size: tuple[int, int], fmt: str) -> bytes:
        out = io.BytesIO()
        Image.effect_noise(size, 40).convert("RGB").save(out, format=fmt)
        return out.getvalue()

    def query(data: bytes) -> ImageQuery:
        return ImageQuery.from_bytes(data, peek_image(data))

    small_jpeg = encoded((800, 600), "JPEG")
    passed = query(small_jpeg)
    assert passed.jpeg == small_jpeg and passed.thumbnail.size == (800, 600)  # decoded lazily
    for data in (encoded((2000, 1000), "JPEG"), encoded((800, 600), "PNG")):
        thumbnailed = query(data)
        assert (
            thumbnailed.jpeg != data and Image.open(io.BytesIO(thumbnailed.jpeg)).format == "JPEG"
        )
        assert max(Image.open(io.BytesIO(thumbnailed.jpeg)).size) <= 1024
        assert max(thumbnailed.thumbnail.size) <= 1024
    with pytest.raises(ImageError, match="truncated or corrupt"):  # checked, not passed on
        query(small_jpeg[: len(small_jpeg) // 2])
