"""The search adapter as a real uvicorn process, on a real Redis, against the fake SerpAPI."""

import asyncio
import base64
import io
import time
from typing import Any

import httpx
import pytest
import redis
from PIL import Image

from hypereyes.images import content_hash, search_thumbnail
from hypereyes_harness.procs import PUBLIC_URLS, SERVICE_AUTH
from hypereyes_harness.supervisor import wait_until
from hypereyes_search.api import Entry
from hypereyes_search.client import (
    CONNECTION_ATTEMPTS,
    SearchClient,
    SearchClientError,
    image_bytes,
    image_ref,
    text,
)
from hypereyes_search.limiter import DEFAULT_KEY as LEASES_KEY
from hypereyes_search.signing import ImageURLSigner
from hypereyes_search.singleflight import LEASE_S
from tests.balancer import Balancer
from tests.conftest import AdapterFactory
from tests.waits import eventually


def png(color: tuple[int, int, int] = (200, 30, 30), size: tuple[int, int] = (64, 48)) -> bytes:
    out = io.BytesIO()
    Image.new("RGB", size, color).save(out, format="PNG")
    return out.getvalue()


def fake_stats(fake: str) -> dict[str, Any]:
    stats: dict[str, Any] = httpx.get(f"{fake}/_control/stats").json()
    return stats


def configure_fake(fake: str, **config: Any) -> None:
    httpx.post(f"{fake}/_control/config", json=config).raise_for_status()


def search_keys(r: redis.Redis) -> list[bytes]:
    return [k for k in r.scan_iter("hx:search:*") if b":lock:" not in k]


async def test_inflight_cap_holds_across_replicas_under_1000_concurrent_entries(
    start_adapter: AdapterFactory, serpapi_env: dict[str, str], fake_serpapi: str
) -> None:
    configure_fake(fake_serpapi, latency_ms=100)
    replicas = [start_adapter(**serpapi_env)[1] for _ in range(2)]
    batches = [[text(f"query {b}-{i}") for i in range(25)] for b in range(40)]  # 1,000 entries
    clients = [SearchClient(url) for url in replicas]
    try:
        responses = await asyncio.gather(
            *(clients[b % 2].search(batch) for b, batch in enumerate(batches))
        )
    finally:
        await asyncio.gather(*(c.aclose() for c in clients))
    results = [r for response in responses for r in response.results]
    assert len(results) == 1000
    assert all(r.error is None and len(r.items) == 3 for r in results)
    stats = fake_stats(fake_serpapi)
    assert stats["requests"] == 1000
    assert stats["peak_inflight"] <= 64
    assert stats["peak_inflight"] >= 48  # the cap is used, not just respected


async def test_the_client_sends_a_batch_again_when_its_connection_is_reset(
    start_adapter: AdapterFactory,
    serpapi_env: dict[str, str],
    fake_serpapi: str,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Behind a balancer (a Service), as when a replica restarts: two connections closed
    unanswered, then the third reaches the adapter; a batch is answered once, and each
    try again is logged."""
    proc, url = start_adapter(**serpapi_env)
    balancer = Balancer([int(url.rpartition(":")[2])])
    with balancer.running():
        balancer.drop_next(2)
        async with SearchClient(balancer.url) as client:
            response = await client.search([text("Eiffel Tower")])
        assert response.results[0].error is None and response.results[0].items
        assert balancer.connections == 3
        assert fake_stats(fake_serpapi)["requests"] == 1
        retries = [r.getMessage() for r in caplog.records if "trying the batch again" in r.msg]
        tries = [f"attempt {n} of {CONNECTION_ATTEMPTS})" for n in (2, 3)]
        assert [m.rpartition("(")[2] for m in retries] == tries

        proc.stop()  # none answers: the client gives up, and says why
        async with SearchClient(balancer.url) as client:
            with pytest.raises(SearchClientError, match="unreachable"):
                await client.search([text("Eiffel Tower")])
        assert balancer.connections == 3 + CONNECTION_ATTEMPTS


async def test_a_second_identical_batch_is_served_from_the_cache(
    start_adapter: AdapterFactory,
    serpapi_env: dict[str, str],
    fake_serpapi: str,
    redis_sync: redis.Redis,
) -> None:
    _, url = start_adapter(**serpapi_env)
    batch: list[Entry] = [text("Eiffel Tower"), image_bytes(png()), text("noresults at all")]
    async with SearchClient(url) as client:
        first = await client.search(batch)
        second = await client.search(batch)
    assert [r.cached for r in first.results] == [False, False, False]
    assert [r.cached for r in second.results] == [True, True, True]
    assert [r.items for r in second.results] == [r.items for r in first.results]
    assert first.results[2].items == []  # SerpAPI's "no results" is an empty answer, not an error
    assert fake_stats(fake_serpapi)["requests"] == 3
    key = search_keys(redis_sync)[0]
    assert 0 < redis_sync.ttl(key) <= 604_800


async def test_single_flight_collapses_100_identical_concurrent_misses_into_one_call(
    start_adapter: AdapterFactory, serpapi_env: dict[str, str], fake_serpapi: str
) -> None:
    configure_fake(fake_serpapi, latency_ms=300)
    replicas = [start_adapter(**serpapi_env)[1] for _ in range(2)]
    clients = [SearchClient(url) for url in replicas]
    try:
        responses = await asyncio.gather(
            *(clients[i % 2].search([text("Grace Hopper")]) for i in range(100))
        )
    finally:
        await asyncio.gather(*(c.aclose() for c in clients))
    assert fake_stats(fake_serpapi)["requests"] == 1
    results = [r.results[0] for r in responses]
    assert all(r.error is None and r.items == results[0].items for r in results)
    assert sum(not r.cached for r in results) == 1  # exactly one caller made the call


async def test_a_replica_killed_leading_an_identical_search_holds_the_others_a_lease_at_most(
    start_adapter: AdapterFactory,
    serpapi_env: dict[str, str],
    fake_serpapi: str,
    redis_sync: redis.Redis,
) -> None:
    """The leader's lock is a lease it renews while its call runs: alive, it outlasts its
    lease; killed, the other replica calls upstream itself once the lease lapses, long
    before the longest a call may take (the default wait here: 145 s)."""
    configure_fake(fake_serpapi, latency_ms=30_000)  # the leader's call outlives it
    (leader, leading), (_, waiting) = start_adapter(**serpapi_env), start_adapter(**serpapi_env)
    first = SearchClient(leading)
    call = asyncio.create_task(first.search([text("Grace Hopper")]))

    def lock_ttls() -> list[int]:
        return [int(redis_sync.pttl(k)) for k in redis_sync.scan_iter("hx:search:*:lock:*")]

    await eventually(lambda: _true(bool(lock_ttls())), timeout_s=10, what="the leader's lock")
    assert 0 < lock_ttls()[0] <= LEASE_S * 1000
    renewed_at = time.monotonic() + LEASE_S  # it is still held a whole lease on: renewed
    await eventually(
        lambda: _true(time.monotonic() > renewed_at and bool(lock_ttls())),
        timeout_s=LEASE_S + 5,
        what="the lock held past its first lease",
    )
    configure_fake(fake_serpapi, latency_ms=0)
    async with SearchClient(waiting) as second:
        follower = asyncio.create_task(second.search([text("Grace Hopper")]))
        await asyncio.sleep(
            0.5
        )  # likely waiting on the lock by now; answered in a lease either way
        leader.kill()
        response = await asyncio.wait_for(follower, timeout=LEASE_S + 10)
    assert response.results[0].error is None and response.results[0].items
    assert fake_stats(fake_serpapi)["requests"] == 2  # the dead leader's, then its own
    call.cancel()
    await first.aclose()


async def _true(value: bool) -> bool:
    return value


async def test_record_then_replay_makes_no_upstream_call(
    start_adapter: AdapterFactory,
    serpapi_env: dict[str, str],
    fake_serpapi: str,
    redis_sync: redis.Redis,
) -> None:
    proc, recorder = start_adapter(**serpapi_env, SEARCH_CACHE_MODE="record")
    async with SearchClient(recorder) as client:
        await client.search([text("Falcon 9"), image_bytes(png())])
    proc.stop()
    assert all(redis_sync.ttl(k) == -1 for k in search_keys(redis_sync))  # kept forever
    recorded = fake_stats(fake_serpapi)["requests"]
    assert recorded == 2

    _, replayer = start_adapter(**serpapi_env, SEARCH_CACHE_MODE="replay")
    async with SearchClient(replayer) as client:
        replay = await client.search([text("Falcon 9"), image_bytes(png()), text("never seen")])
    assert [r.cached for r in replay.results[:2]] == [True, True]
    assert replay.results[2].error is not None
    assert replay.results[2].error.type == "cache_miss"
    assert fake_stats(fake_serpapi)["requests"] == recorded


async def test_one_failing_entry_leaves_the_others_intact_and_is_not_cached(
    start_adapter: AdapterFactory,
    serpapi_env: dict[str, str],
    fake_serpapi: str,
    redis_sync: redis.Redis,
) -> None:
    configure_fake(fake_serpapi, fail_substrings=["boom"], fail_status=500)
    _, url = start_adapter(**serpapi_env, SERPAPI_MAX_RETRIES=2)
    async with SearchClient(url) as client:
        response = await client.search([text("alpha"), text("boom"), text("gamma")])
    ok, failed, ok2 = response.results
    assert ok.error is None and ok2.error is None and len(ok.items) == 3
    assert failed.error is not None and failed.items == []
    assert failed.error.type == "upstream_unavailable"
    assert "500" in failed.error.message
    assert fake_stats(fake_serpapi)["queries"].count("boom") == 3  # 1 try + 2 retries
    assert len(search_keys(redis_sync)) == 2  # the error was not cached


async def test_429_with_retry_after_is_retried_until_it_succeeds(
    start_adapter: AdapterFactory, serpapi_env: dict[str, str], fake_serpapi: str
) -> None:
    configure_fake(fake_serpapi, fail_next=2, fail_status=429, retry_after=0.2)
    _, url = start_adapter(**serpapi_env)
    async with SearchClient(url) as client:
        response = await client.search([text("patience")])
    assert response.results[0].error is None
    assert response.results[0].latency_ms >= 400  # two Retry-After pauses of 0.2 s
    assert fake_stats(fake_serpapi)["requests"] == 3


async def test_a_slow_upstream_times_out_as_upstream_timeout(
    start_adapter: AdapterFactory, serpapi_env: dict[str, str], fake_serpapi: str
) -> None:
    configure_fake(fake_serpapi, latency_ms=3000)
    _, url = start_adapter(**serpapi_env, SERPAPI_TIMEOUT_S=0.3, SERPAPI_MAX_RETRIES=1)
    async with SearchClient(url) as client:
        result = (await client.search([text("glacial")])).results[0]
    assert result.error is not None and result.error.type == "upstream_timeout"
    assert "timed out after 0.3 s" in result.error.message
    assert fake_stats(fake_serpapi)["requests"] == 2  # retried once


async def test_client_errors_from_serpapi_are_not_retried_and_never_show_the_key(
    start_adapter: AdapterFactory,
    serpapi_env: dict[str, str],
    fake_serpapi: str,
    redis_sync: redis.Redis,
) -> None:
    secret = "sk-very-secret-serpapi-key"
    proc, url = start_adapter(**{**serpapi_env, "SERPAPI_API_KEY": secret})
    async with SearchClient(url) as client:
        response = await client.search([text("who am I"), image_bytes(png())])
    for result in response.results:
        assert result.error is not None and result.error.type == "upstream_error"
        assert "Invalid API key" in result.error.message
    assert fake_stats(fake_serpapi)["requests"] == 2
    metrics = httpx.get(f"{url}/metrics").text
    stored = b"".join(redis_sync.dump(k) or b"" for k in redis_sync.scan_iter("*"))
    keys = b" ".join(redis_sync.scan_iter("*"))
    proc.stop()
    for place in (response.model_dump_json(), metrics, proc.log()):
        assert secret not in place
    assert secret.encode() not in stored + keys


async def test_the_circuit_breaker_stops_calls_to_a_failing_upstream(
    start_adapter: AdapterFactory, serpapi_env: dict[str, str], fake_serpapi: str
) -> None:
    configure_fake(fake_serpapi, fail_substrings=["q"], fail_status=503)
    _, url = start_adapter(
        **serpapi_env, SERPAPI_MAX_RETRIES=0, SEARCH_BREAKER_FAILURES=3, SEARCH_BREAKER_RESET_S=60
    )
    async with SearchClient(url) as client:
        for i in range(3):
            result = (await client.search([text(f"q{i}")])).results[0]
            assert result.error is not None and result.error.type == "upstream_unavailable"
        result = (await client.search([text("q-after")])).results[0]
    assert result.error is not None and result.error.type == "circuit_open"
    assert fake_stats(fake_serpapi)["requests"] == 3
    assert (
        'hypereyes_search_breaker_open{backend="serpapi"} 1.0' in httpx.get(f"{url}/metrics").text
    )


async def test_a_full_queue_answers_overloaded_instead_of_hanging(
    start_adapter: AdapterFactory, serpapi_env: dict[str, str], fake_serpapi: str
) -> None:
    configure_fake(fake_serpapi, latency_ms=1500)
    _, url = start_adapter(
        **serpapi_env, SEARCH_MAX_INFLIGHT=2, SEARCH_QUEUE_MAX=3, SEARCH_QUEUE_TIMEOUT_S=0.5
    )
    async with SearchClient(url) as client:
        response = await client.search([text(f"slow {i}") for i in range(8)])
    errors = [r.error.type if r.error else None for r in response.results]
    assert errors.count(None) == 2  # the two that got the slots
    assert errors.count("overloaded") == 6  # 3 rejected at once, 3 timed out in the queue
    assert fake_stats(fake_serpapi)["peak_inflight"] == 2


async def test_a_killed_replicas_leases_expire(
    start_adapter: AdapterFactory,
    serpapi_env: dict[str, str],
    fake_serpapi: str,
    redis_sync: redis.Redis,
) -> None:
    configure_fake(fake_serpapi, latency_ms=30_000)
    doomed, url = start_adapter(**serpapi_env, SEARCH_LEASE_TTL_S=1)
    pending = asyncio.create_task(
        httpx.AsyncClient(timeout=60, headers=SERVICE_AUTH).post(
            f"{url}/v1/search", json={"entries": [{"text": f"hang {i}"} for i in range(10)]}
        )
    )
    await asyncio.to_thread(
        wait_until, lambda: redis_sync.zcard(LEASES_KEY) == 10, timeout_s=15, what="10 leases"
    )
    await asyncio.sleep(1.5)  # longer than the TTL: a live replica keeps renewing
    assert redis_sync.zcard(LEASES_KEY) == 10
    doomed.kill()
    with pytest.raises(httpx.HTTPError):
        await pending
    # The next acquirer reaps expired leases; a survivor with cap 10 gets all 10 slots.
    configure_fake(fake_serpapi, latency_ms=0)
    _, survivor = start_adapter(**serpapi_env, SEARCH_MAX_INFLIGHT=10, SEARCH_QUEUE_TIMEOUT_S=10)
    async with SearchClient(survivor) as client:
        response = await client.search([text(f"after {i}") for i in range(10)])
    assert all(r.error is None for r in response.results)
    assert redis_sync.zcard(LEASES_KEY) == 0


async def test_image_search_goes_through_a_signed_url_that_serpapi_fetches(
    start_adapter: AdapterFactory, serpapi_env: dict[str, str], fake_serpapi: str
) -> None:
    original = png((10, 120, 240), (1600, 900))
    _, url = start_adapter(**serpapi_env, SERPAPI_IMAGE_ENGINE="google_reverse_image")
    async with SearchClient(url) as client:
        result = (await client.search([image_bytes(original)])).results[0]
    assert result.error is None
    from hypereyes.images import decode_image

    sent = search_thumbnail(decode_image(original).image)  # 1024 px, JPEG q95
    assert fake_stats(fake_serpapi)["fetched_sha256"] == [content_hash(sent)]
    assert content_hash(sent)[:12] in result.items[0].title
    forged = f"{PUBLIC_URLS[url]}/v1/images/{'a' * 64}.9999999999.forged"
    assert httpx.get(forged).status_code == 404


async def test_an_image_ref_is_read_from_redis(
    start_adapter: AdapterFactory, redis_sync: redis.Redis
) -> None:
    astronaut = (
        __import__("hypereyes_search.settings", fromlist=["x"]).DEMO_CORPUS_DIR
        / "images/astronaut.jpg"
    ).read_bytes()
    sha = content_hash(astronaut)
    redis_sync.set(f"hx:img:{sha}", astronaut, ex=60)
    _, url = start_adapter()  # the local backend over the demo corpus
    async with SearchClient(url) as client:
        result = (await client.search([image_ref(sha)])).results[0]
        with pytest.raises(SearchClientError, match="no image is stored under this sha256"):
            await client.search([image_ref("0" * 64)])
    assert result.backend == "local"
    assert result.items[0].url == "https://en.wikipedia.org/wiki/Eileen_Collins"


def _bomb() -> str:
    out = io.BytesIO()
    Image.new("1", (9000, 5000)).save(out, format="PNG")  # 45 MP in a few kB
    return base64.b64encode(out.getvalue()).decode()


BAD_ENTRIES: list[tuple[str, dict[str, Any], str]] = [
    ("over-long query", {"text": "x" * 1001}, "1001 characters; the limit is 1000"),
    ("blank query", {"text": "  \n"}, "the query is blank"),
    ("neither text nor image", {"url": "x"}, "an entry is"),
    ("bad base64", {"image": {"data": "@@@"}}, "not valid base64"),
    (
        "not an image",
        {"image": {"data": base64.b64encode(b"hello").decode()}},
        "not an image in an allowed format",
    ),
    ("pixel bomb", {"image": {"data": _bomb()}}, "the limit is 40,000,000"),
    ("unknown ref", {"image": {"ref": "0" * 64}}, "no image is stored"),
    ("bad ref", {"image": {"ref": "xyz"}}, "String should match pattern"),
]
BAD_BODIES: list[tuple[str, bytes, str]] = [
    ("malformed JSON", b'{"entries": [', "not valid JSON"),
    ("not an object", b"[1, 2]", "the body must be a JSON object"),
    ("empty batch", b'{"entries": []}', "the batch is empty"),
    (
        "over the batch limit",
        b'{"entries": [' + b",".join([b'{"text": "x"}'] * 33) + b"]}",
        "33 entries; the limit is 32",
    ),
    ("top_k out of range", b'{"entries": [{"text": "x"}], "top_k": 0}', "top_k"),
    ("an entry that is not an object", b'{"entries": ["hello", null]}', "an entry is"),
    ("an image that is not an object", b'{"entries": [{"image": "x"}]}', "an image is"),
    ("a lone surrogate", b'{"entries": [{"text": "a\\ud800b"}]}', "not valid Unicode"),
] + [
    # A bad entry beside a good one: the whole batch is refused, the good one not searched.
    (case, httpx.Request("POST", "/", json={"entries": [{"text": "good"}, entry]}).content, msg)
    for case, entry, msg in BAD_ENTRIES
]


@pytest.fixture(scope="module")
def strict_adapter(redis_url: str, fake_serpapi_session: str) -> Any:
    from hypereyes_harness.procs import start_search_adapter
    from tests.conftest import FAKE_SERPAPI_KEY

    proc, url = start_search_adapter(
        {
            "REDIS_URL": redis_url,
            "SEARCH_BACKEND": "serpapi",
            "SERPAPI_API_KEY": FAKE_SERPAPI_KEY,
            "SERPAPI_BASE_URL": fake_serpapi_session,
        }
    )
    yield url
    proc.stop()


@pytest.mark.parametrize(("case", "body", "message"), BAD_BODIES, ids=[c[0] for c in BAD_BODIES])
def test_bad_input_is_a_clear_4xx_and_nothing_is_searched_or_cached(
    strict_adapter: str,
    fake_serpapi: str,
    redis_sync: redis.Redis,
    case: str,
    body: bytes,
    message: str,
) -> None:
    response = httpx.post(
        f"{strict_adapter}/v1/search",
        content=body,
        headers={"content-type": "application/json", **SERVICE_AUTH},
    )
    assert response.status_code == 422, response.text
    assert message in response.json()["error"]["message"]
    assert "Traceback" not in response.text
    assert fake_stats(fake_serpapi)["requests"] == 0
    assert search_keys(redis_sync) == []


def test_a_body_over_the_limit_is_refused_with_413(
    start_adapter: AdapterFactory, fake_serpapi: str
) -> None:
    _, url = start_adapter(SEARCH_MAX_BODY_BYTES=1000)
    body = {"entries": [{"text": "x" * 2000}]}
    response = httpx.post(f"{url}/v1/search", json=body, headers=SERVICE_AUTH)
    assert response.status_code == 413
    assert "over the limit of 1,000 bytes" in response.json()["error"]["message"]

    def chunks() -> Any:
        yield b'{"entries": [{"text": "'
        yield b"y" * 2000
        yield b'"}]}'

    chunked = httpx.post(
        f"{url}/v1/search",
        content=chunks(),
        headers={"content-type": "application/json", **SERVICE_AUTH},
    )
    assert chunked.status_code == 413


async def test_an_unreadable_cached_value_is_a_miss_not_an_error(
    start_adapter: AdapterFactory,
    serpapi_env: dict[str, str],
    fake_serpapi: str,
    redis_sync: redis.Redis,
) -> None:
    _, url = start_adapter(**serpapi_env)
    async with SearchClient(url) as client:
        await client.search([text("Apollo 11")])
        for key in search_keys(redis_sync):
            redis_sync.set(key, b'{"stored_at": "yesterday", "items": 7}')
        again = (await client.search([text("Apollo 11")])).results[0]
    assert again.error is None and not again.cached and len(again.items) == 3
    assert fake_stats(fake_serpapi)["requests"] == 2


def test_a_lost_redis_is_a_503_for_the_batch_and_for_an_image_link(fake_serpapi: str) -> None:
    from hypereyes_harness.procs import start_search_adapter
    from hypereyes_harness.supervisor import redis_server

    key = "a-signing-key-for-this-test"
    with redis_server() as private:
        env = {"REDIS_URL": private, "REDIS_SOCKET_TIMEOUT_S": "1", "SEARCH_URL_SIGNING_KEY": key}
        proc, url = start_search_adapter(env)
    try:  # the Redis server is gone now
        body = {"entries": [{"text": "x"}]}
        response = httpx.post(f"{url}/v1/search", json=body, headers=SERVICE_AUTH, timeout=30)
        assert response.status_code == 503 and response.headers["retry-after"] == "1"
        assert "Redis is unavailable" in response.json()["error"]["message"]
        token = ImageURLSigner(key.encode(), ttl_s=60).sign("0" * 64)
        link = httpx.get(f"{PUBLIC_URLS[url]}/v1/images/{token}", timeout=30)  # SerpAPI
        assert link.status_code == 503 and link.headers["retry-after"] == "1"
        assert httpx.get(f"{url}/readyz").status_code == 503
    finally:
        proc.stop()


def test_a_non_ascii_image_token_is_a_404(start_adapter: AdapterFactory) -> None:
    _, url = start_adapter()
    assert httpx.get(f"{PUBLIC_URLS[url]}/v1/images/{'a' * 64}.1.%C3%A9").status_code == 404


def test_health_readiness_and_metrics(start_adapter: AdapterFactory) -> None:
    _, url = start_adapter()
    assert httpx.get(f"{url}/healthz").json() == {"status": "ok"}
    assert httpx.get(f"{url}/readyz").json() == {"status": "ready", "backend": "local"}
    body = {"entries": [{"text": "Hubble"}, {"text": "Hubble"}]}
    httpx.post(f"{url}/v1/search", json=body, headers=SERVICE_AUTH)
    metrics = httpx.get(f"{url}/metrics").text
    for line in (
        'hypereyes_search_requests_total{backend="local",kind="text",outcome="ok"} 2.0',
        'hypereyes_search_batches_total{status="200"} 1.0',
        'hypereyes_search_cache_misses_total{kind="text"} 2.0',
        "hypereyes_search_inflight_limit 64.0",
        "hypereyes_search_queue_wait_seconds_bucket",
    ):
        assert line in metrics
