"""Quick checks of the fake SerpAPI server (tests/fakes/serpapi.py)."""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import importlib.util
import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import httpx
import pytest
import uvicorn
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import Route


def _load_fake() -> ModuleType:
    # Load by path under a private name so a real `serpapi` package can never shadow it.
    spec = importlib.util.spec_from_file_location(
        "fake_serpapi", Path(__file__).with_name("serpapi.py")
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["fake_serpapi"] = module
    spec.loader.exec_module(module)
    return module


fake = _load_fake()
KEY = "test-key"
IMAGE = b"\x89PNG\r\n\x1a\n fake image bytes for the lens test"


@contextlib.contextmanager
def _running(asgi_app: Any) -> Iterator[tuple[str, uvicorn.Server]]:
    """Run an ASGI app on a real uvicorn server in a thread: its base URL and server."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(asgi_app, log_level="error", lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.01)
    assert server.started
    try:
        yield f"http://127.0.0.1:{port}", server
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        sock.close()


def _serve(asgi_app: Any) -> Iterator[str]:
    with _running(asgi_app) as (url, _):
        yield url


@pytest.fixture(scope="module")
def fake_url() -> Iterator[str]:
    yield from _serve(fake.app)


@pytest.fixture(scope="module")
def image_server() -> Iterator[str]:
    """A tiny real HTTP server for the engines that fetch images."""

    async def image(request: Request) -> Response:
        return Response(IMAGE, media_type="image/png")

    async def missing(request: Request) -> Response:
        return Response(b"nope", status_code=404)

    yield from _serve(Starlette(routes=[Route("/img.png", image), Route("/missing.png", missing)]))


@pytest.fixture
def client(fake_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[httpx.Client]:
    monkeypatch.delenv("FAKE_SERPAPI_KEY", raising=False)
    with httpx.Client(base_url=fake_url, trust_env=False, timeout=10) as c:
        assert c.post("/_control/reset").status_code == 200
        yield c
        c.post("/_control/reset")


def _search(client: httpx.Client, **params: Any) -> httpx.Response:
    return client.get("/search.json", params={"api_key": KEY, **params})


def test_google_shape_and_determinism(client: httpx.Client) -> None:
    resp = _search(client, engine="google", q="Eiffel Tower height")
    assert resp.status_code == 200
    body = resp.json()
    meta = body["search_metadata"]
    assert meta["status"] == "Success"
    for key in ("id", "created_at", "processed_at", "total_time_taken", "google_url"):
        assert key in meta
    assert meta["json_endpoint"].endswith(f"{meta['id']}.json")
    assert body["search_parameters"]["q"] == "Eiffel Tower height"
    info = body["search_information"]
    assert info["organic_results_state"] == "Results for exact spelling"
    assert info["query_displayed"] == "Eiffel Tower height"
    assert info["total_results"] > 0
    results = body["organic_results"]
    assert [r["position"] for r in results] == [1, 2, 3, 4, 5]
    for r in results:
        assert "Eiffel Tower height" in r["title"]
        assert "Eiffel Tower height" in r["snippet"]
        assert r["link"] == f"https://example.org/eiffel-tower-height/{r['position']}"
        expected = {"redirect_link", "displayed_link", "snippet_highlighted_words", "source"}
        assert expected <= set(r)

    again = _search(client, engine="google", q="Eiffel Tower height").json()
    timing = ("created_at", "processed_at", "total_time_taken")
    for doc in (body, again):
        for key in timing:
            doc["search_metadata"].pop(key)
    assert again == body
    assert client.get("/search", params={"api_key": KEY, "q": "x"}).status_code == 200


def test_no_results_shape(client: httpx.Client) -> None:
    resp = _search(client, engine="google", q="xyz noresults abc")
    assert resp.status_code == 200
    body = resp.json()
    assert body["search_information"]["organic_results_state"] == "Fully empty"
    assert body["error"] == "Google hasn't returned any results for this query."
    assert "organic_results" not in body


def test_auth_and_bad_requests(client: httpx.Client, monkeypatch: pytest.MonkeyPatch) -> None:
    resp = client.get("/search.json", params={"engine": "google", "q": "a", "api_key": "wrong"})
    assert resp.status_code == 401
    assert resp.json() == {"error": fake.INVALID_KEY_ERROR}
    monkeypatch.setenv("FAKE_SERPAPI_KEY", "other")
    assert _search(client, q="a").status_code == 401
    assert client.get("/search.json", params={"api_key": "other", "q": "a"}).status_code == 200
    monkeypatch.delenv("FAKE_SERPAPI_KEY")

    resp = _search(client, engine="google")
    assert (resp.status_code, resp.json()) == (400, {"error": "Missing query `q` parameter."})
    resp = _search(client, engine="google_lens")
    assert resp.json() == {"error": "Missing query `url` parameter."}
    resp = _search(client, engine="xyz", q="a")
    assert (resp.status_code, resp.json()) == (400, {"error": "Unsupported `xyz` search engine."})


def test_fail_next_retry_after_and_substrings(client: httpx.Client) -> None:
    cfg = client.post(
        "/_control/config", json={"fail_next": 2, "fail_status": 429, "retry_after": 1.5}
    ).json()
    assert cfg["fail_next"] == 2 and cfg["latency_ms"] == 0.0
    for _ in range(2):
        resp = _search(client, q="retry me")
        assert resp.status_code == 429
        assert resp.headers["retry-after"] == "1.5"
        assert "run out of searches" in resp.json()["error"]
    assert _search(client, q="retry me").status_code == 200

    client.post("/_control/config", json={"fail_status": 503, "fail_substrings": ["boom"]})
    resp = _search(client, q="a boom query")
    assert resp.status_code == 503 and set(resp.json()) == {"error"}
    assert _search(client, q="fine").status_code == 200
    stats = client.get("/_control/stats").json()
    assert stats["failures"] == 3
    assert stats["queries"] == ["retry me"] * 3 + ["a boom query", "fine"]

    bad = client.post("/_control/config", json={"latency": 5})
    assert bad.status_code == 400


def test_failures_drawn_from_several_statuses_and_hangs(client: httpx.Client) -> None:
    client.post("/_control/config", json={"error_rate": 1, "fail_statuses": [429, 503]})
    statuses = {_search(client, q=f"q{i}").status_code for i in range(40)}
    assert statuses == {429, 503}  # 2^-39 that one of them is never drawn

    client.post("/_control/config", json={"error_rate": 0, "hang_rate": 1, "hang_ms": 30_000})
    with pytest.raises(httpx.ReadTimeout):
        client.get("/search.json", params={"api_key": KEY, "q": "hangs"}, timeout=0.3)
    client.post("/_control/config", json={"hang_rate": 0})
    deadline = time.monotonic() + 5  # the caller gone, its search is no longer in flight
    while client.get("/_control/stats").json()["inflight"] and time.monotonic() < deadline:
        time.sleep(0.02)
    assert client.get("/_control/stats").json()["inflight"] == 0
    assert _search(client, q="answers").status_code == 200
    assert client.post("/_control/config", json={"fail_statuses": [200]}).status_code == 400


def test_a_caller_that_hangs_up_and_asks_again_is_one_search_in_flight() -> None:
    """A hang-up the server has read when a search starts is counted out before that
    search counts in, though the task that would notice it has not run yet: the server's
    loop is held while a search arrives and the caller of a hanging one hangs up, so it
    reads both at once."""
    request = "GET /search.json?api_key={key}&q={q} HTTP/1.1\r\nHost: fake\r\n\r\n"
    with _running(fake.app) as (url, server), httpx.Client(base_url=url) as client:
        client.post("/_control/reset")
        client.post("/_control/config", json={"hang_rate": 1, "hang_ms": 30_000})
        address = ("127.0.0.1", server.servers[0].sockets[0].getsockname()[1])
        left, again = socket.create_connection(address), socket.create_connection(address)
        try:
            left.sendall(request.format(key=KEY, q="hangs").encode())
            deadline = time.monotonic() + 5
            while client.get("/_control/stats").json()["inflight"] < 1:
                assert time.monotonic() < deadline, "the first search never started"
                time.sleep(0.01)
            client.post("/_control/config", json={"hang_rate": 0})
            server.servers[0].get_loop().call_soon_threadsafe(time.sleep, 0.3)
            time.sleep(0.05)  # the loop is asleep: what follows is read in one batch
            again.sendall(request.format(key=KEY, q="again").encode())
            left.close()
            assert again.recv(65536).startswith(b"HTTP/1.1 200")
        finally:
            left.close()
            again.close()
        assert client.get("/_control/stats").json()["peak_inflight"] == 1


def test_peak_inflight_with_concurrency() -> None:
    n = 50

    async def scenario() -> dict[str, Any]:
        transport = httpx.ASGITransport(app=fake.app)
        async with httpx.AsyncClient(transport=transport, base_url="http://fake") as ac:
            await ac.post("/_control/reset")
            await ac.post("/_control/config", json={"latency_ms": 50})
            started = time.monotonic()
            resps = await asyncio.gather(
                *(ac.get("/search.json", params={"api_key": KEY, "q": f"q{i}"}) for i in range(n))
            )
            elapsed = time.monotonic() - started
            assert all(r.status_code == 200 for r in resps)
            assert elapsed < 2.0  # requests slept concurrently, not one after another
            stats: dict[str, Any] = (await ac.get("/_control/stats")).json()
            await ac.post("/_control/reset")
            return stats

    stats = asyncio.run(scenario())
    assert stats["peak_inflight"] == n
    assert stats["inflight"] == 0
    assert stats["requests"] == n
    at_peak = stats["at_peak"]  # what each search was doing when the peak was reached
    assert len(at_peak) == n and {f["engine"] for f in at_peak} == {"google"}
    assert all(f["doing"] in ("answering", "waiting (latency)") for f in at_peak)
    assert stats["by_engine"] == {"google": n}
    assert sorted(stats["queries"]) == sorted(f"q{i}" for i in range(n))


def test_image_engines_fetch(client: httpx.Client, image_server: str) -> None:
    sha = hashlib.sha256(IMAGE).hexdigest()
    body = _search(client, engine="google_lens", url=f"{image_server}/img.png").json()
    assert body["search_metadata"]["status"] == "Success"
    assert "knowledge_graph" not in body
    matches = body["visual_matches"]
    assert len(matches) == 5 and all(sha[:12] in m["title"] for m in matches)
    assert {"source_icon", "thumbnail_width", "image", "image_height"} <= set(matches[0])

    rev = _search(client, engine="google_reverse_image", image_url=f"{image_server}/img.png")
    rev_body = rev.json()
    assert all(sha[:12] in r["title"] for r in rev_body["image_results"])
    assert set(rev_body["knowledge_graph"]) == {"title", "description"}
    assert "total_results" in rev_body["search_information"]

    for url in (f"{image_server}/missing.png", "http://127.0.0.1:9/none.png", "not a url"):
        resp = _search(client, engine="google_lens", url=url)
        assert resp.status_code == 200
        assert resp.json()["search_metadata"]["status"] == "Error"
        assert resp.json()["error"].startswith("Couldn't get image.")
    stats = client.get("/_control/stats").json()
    assert stats["fetched_sha256"] == [sha, sha]
    assert stats["by_engine"] == {"google_lens": 4, "google_reverse_image": 1}


def test_reset(client: httpx.Client) -> None:
    client.post("/_control/config", json={"latency_ms": 5, "fail_next": 1})
    assert _search(client, q="a").status_code == 500
    assert client.get("/_control/stats").json()["requests"] == 1
    assert client.post("/_control/reset").status_code == 200
    stats = client.get("/_control/stats").json()
    assert stats == {
        "requests": 0,
        "by_engine": {},
        "inflight": 0,
        "peak_inflight": 0,
        "at_peak": [],
        "queries": [],
        "failures": 0,
        "fetched_sha256": [],
    }
    assert client.post("/_control/config", json={}).json() == fake.DEFAULT_CONFIG
    assert client.get("/healthz").json() == {"status": "ok"}
