"""Every Server-Sent Event the gateway streams is one its OpenAPI document describes (3.2's
`itemSchema` of the route's `text/event-stream`): on the whole stack as real processes,
each stream route's events, read end to end — and the cut-off errors its stream makes
when the store fails under it — validate against the branch of the `itemSchema` that the
event's `event:` selects, with the `data:` parsed as JSON validated against that
branch's `contentSchema` (Draft 2020-12, references resolved in the document); and every
branch is met by some real event."""

import base64
import functools
import json
from collections.abc import AsyncIterator, Iterator
from typing import Any, cast

import httpx
import pytest
from jsonschema import Draft202012Validator  # type: ignore[import-untyped]  # no stubs
from redis.exceptions import ConnectionError as RedisConnectionError

from demo.mosaics import HERE, MOSAICS
from hypereyes_api.events import RunEvent
from hypereyes_api.runs import RunInfo
from hypereyes_gateway.gateway import Gateway
from hypereyes_gateway.openai.chat.serving import RunCompletion, chunks
from hypereyes_gateway.openai.responses import router as responses_router
from hypereyes_gateway.routes import runs
from hypereyes_harness.stack import Stack, stack
from hypereyes_orchestrator.client import TooSlow
from tests.waits import eventually

MOSAIC = MOSAICS[0]  # two people: two regions, then two queries, then the answer
ROUTES = {
    "ask": ("post", "/v1/ask"),
    "events": ("get", "/v1/runs/{run_id}/events"),
    "chat": ("post", "/v1/chat/completions"),
    "responses": ("post", "/v1/responses"),
    "retrieve": ("get", "/v1/responses/{response_id}"),
}
"""The stream routes, as the document names them."""

STREAM = {"stream": "true"}
SseEvent = dict[str, str]
"""One event as an SSE parser hands it over: `data`, and `event` and `id` when sent."""


@pytest.fixture(scope="module")
def hx() -> Iterator[Stack]:
    with stack(sim_env={"SIM_TTFT_MS": "400"}) as running:  # 400: time to cancel a run
        yield running


@pytest.fixture
async def http(hx: Stack) -> AsyncIterator[httpx.AsyncClient]:
    async with httpx.AsyncClient(base_url=hx.gateway, headers=hx.headers(), timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def document(hx: Stack) -> "Documented":
    spec = httpx.get(f"{hx.gateway}/openapi.json").raise_for_status().json()
    return Documented(spec)


class Documented:
    """The document's streams: each event checked against its route's `itemSchema`, and
    the branches each route's events met."""

    def __init__(self, spec: dict[str, Any]) -> None:
        self.spec = spec
        # Validating a schema of the document against this one resolves its references.
        self._root = Draft202012Validator(spec)
        self.met: dict[str, set[int]] = {route: set() for route in ROUTES}

    def item_schema(self, route: str) -> dict[str, Any]:
        method, path = ROUTES[route]
        content = self.spec["paths"][path][method]["responses"]["200"]["content"]
        media = content["text/event-stream"]
        assert "itemSchema" in media, f"{method} {path}: no itemSchema for its events"
        item: dict[str, Any] = media["itemSchema"]
        return item

    def check(self, route: str, events: list[SseEvent]) -> list[str]:
        """Each event valid by the branch its `event:` selects; their `event:`s."""
        item = self.item_schema(route)
        branches = item["oneOf"]
        for event in events:
            self._root.evolve(schema=item).validate(event)
            matched = [
                n
                for n, branch in enumerate(branches)
                if self._root.evolve(schema=branch).is_valid(event)
            ]
            assert len(matched) == 1, (route, event, matched)
            data = branches[matched[0]]["properties"]["data"]
            if "contentSchema" in data:
                assert data["contentMediaType"] == "application/json"
                # contentSchema is an annotation to a validator: applied to the parsed data.
                self._root.evolve(schema=data["contentSchema"]).validate(json.loads(event["data"]))
            self.met[route].add(matched[0])
        return [event.get("event", "") for event in events]

    def unmet(self, route: str) -> list[Any]:
        """The branches of the route's `itemSchema` that no event checked so far met."""
        branches = self.item_schema(route)["oneOf"]
        return [
            branch["properties"].get("event", branch["properties"]["data"])
            for n, branch in enumerate(branches)
            if n not in self.met[route]
        ]


def parsed(stream: str | bytes) -> list[SseEvent]:
    """A stream's events, as the SSE parsing rules give them (comments skipped)."""
    text = stream.decode() if isinstance(stream, bytes) else stream
    events = []
    for block in text.replace("\r\n", "\n").split("\n\n"):
        event: SseEvent = {}
        data: list[str] = []
        for line in block.split("\n"):
            if not line or line.startswith(":"):
                continue
            name, _, value = line.partition(":")
            value = value.removeprefix(" ")
            if name == "data":
                data.append(value)
            elif name in ("event", "id"):
                event[name] = value
        if data:
            events.append(event | {"data": "\n".join(data)})
    return events


def image() -> str:
    return "data:image/jpeg;base64," + base64.b64encode((HERE / MOSAIC.file).read_bytes()).decode()


async def read(http: httpx.AsyncClient, method: str, url: str, **kwargs: Any) -> list[SseEvent]:
    response = await http.request(method, url, **kwargs)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].startswith("text/event-stream")
    return parsed(response.text)


class StoreFails:
    """A gateway whose store fails under a stream that has begun: read too slowly (the
    run's events), or Redis gone (the run's record)."""

    async def info(self, key_id: str, run_id: str) -> RunInfo:
        raise RedisConnectionError("connection refused")

    def follow(self, key_id: str, run_id: str, after: str = "0-0") -> AsyncIterator[RunEvent]:
        return self._cut_off()

    async def _cut_off(self) -> AsyncIterator[RunEvent]:
        for event in list[RunEvent]():
            yield event
        raise TooSlow


async def cut_off(stream: AsyncIterator[bytes]) -> list[SseEvent]:
    return parsed(b"".join([frame async for frame in stream]))


FAILING = cast(Gateway, StoreFails())


def test_the_document_is_openapi_3_2_and_its_streams_have_an_item_schema_alone(
    document: Documented,
) -> None:
    assert document.spec["openapi"] == "3.2.0"
    for route, (method, path) in ROUTES.items():
        media = document.spec["paths"][path][method]["responses"]["200"]["content"]
        # 3.2: a `schema` of a stream is the whole of it, as an array of its events.
        assert "schema" not in media["text/event-stream"], route
        Draft202012Validator.check_schema(document.item_schema(route))


async def test_a_runs_events_as_asked_and_as_followed(
    document: Documented, http: httpx.AsyncClient
) -> None:
    body = {"question": MOSAIC.question, "images": [{"data": image()}], "options": {"stream": True}}
    answered = await read(http, "POST", "/v1/ask", json=body)
    kinds = document.check("ask", answered)
    assert kinds[:2] == ["run.queued", "run.started"] and kinds[-1] == "run.finished", kinds
    run_id = json.loads(answered[0]["data"])["id"]
    followed = await read(http, "GET", f"/v1/runs/{run_id}/events")
    assert document.check("events", followed) == kinds[1:]
    # A run out of time: its `error`, then `run.finished`.
    body = {"question": MOSAIC.question, "options": {"stream": True, "timeout_s": 0.6}}
    timed_out = await read(http, "POST", "/v1/ask", json=body)
    assert document.check("ask", timed_out)[-2:] == ["error", "run.finished"]
    run_id = json.loads(timed_out[0]["data"])["id"]
    document.check("events", await read(http, "GET", f"/v1/runs/{run_id}/events"))
    # The store failing under a stream: `stream.error`, its last event.
    for route in ("ask", "events"):
        stream = runs.stream(FAILING, "key", run_id, "0-0", trajectory=False)
        assert document.check(route, await cut_off(stream)) == ["stream.error"]
    assert document.unmet("ask") == [] and document.unmet("events") == []


async def test_a_chat_completions_chunks_then_done(
    document: Documented, http: httpx.AsyncClient
) -> None:
    content = [
        {"type": "text", "text": MOSAIC.question},
        {"type": "image_url", "image_url": {"url": image()}},
    ]
    body = {
        "model": "hypereyes",
        "messages": [{"role": "user", "content": content}],
        "stream": True,
        "stream_options": {"include_usage": True},
    }
    events = await read(http, "POST", "/v1/chat/completions", json=body)
    document.check("chat", events)
    assert events[-1] == {"data": "[DONE]"} and len(events) > 4
    assert json.loads(events[-2]["data"])["usage"]["total_tokens"] > 0
    # Cut off: OpenAI's error body, then `[DONE]`.
    completion = RunCompletion("run_0123", "hypereyes", None)
    info = functools.partial(FAILING.info, "key", "run_0123")
    stream = chunks(completion, FAILING.follow("key", "run_0123"), info, False)
    failed = await cut_off(stream)
    document.check("chat", failed)
    assert "error" in json.loads(failed[-2]["data"]) and failed[-1] == {"data": "[DONE]"}
    assert document.unmet("chat") == []


async def test_the_responses_streams_as_created_retrieved_cut_and_cancelled(
    document: Documented, http: httpx.AsyncClient
) -> None:
    asked = [
        {
            "role": "user",
            "content": [
                {"type": "input_text", "text": MOSAIC.question},
                {"type": "input_image", "image_url": image()},
            ],
        }
    ]
    body: dict[str, Any] = {"model": "hypereyes", "input": asked, "stream": True}
    # As it ends: `response.completed`; its answer cut by `max_output_tokens`, incomplete.
    for extra, last in (
        ({}, "response.completed"),
        ({"max_output_tokens": 1}, "response.incomplete"),
    ):
        created = await read(http, "POST", "/v1/responses", json=body | extra)
        kinds = document.check("responses", created)
        assert kinds[0] == "response.created" and kinds[-1] == last, kinds
        response_id = json.loads(created[0]["data"])["response"]["id"]
        url = f"/v1/responses/{response_id}"
        assert document.check("retrieve", await read(http, "GET", url, params=STREAM)) == kinds
    # Cancelled while it runs: `response.failed`; its stream resumed after an event.
    queued = await http.post("/v1/responses", json=body | {"stream": False, "background": True})
    response_id = queued.json()["id"]

    async def status(wanted: str) -> bool:
        return bool((await http.get(f"/v1/responses/{response_id}")).json()["status"] == wanted)

    await eventually(lambda: status("in_progress"), timeout_s=30, what="the response to run")
    assert (await http.post(f"/v1/responses/{response_id}/cancel")).status_code == 200
    await eventually(lambda: status("cancelled"), timeout_s=30, what="it to be cancelled")
    url, after = f"/v1/responses/{response_id}", STREAM | {"starting_after": "1"}
    for route in ("responses", "retrieve"):  # the same events, whichever route made them
        assert document.check(route, await read(http, "GET", url, params=after))[-1] == (
            "response.failed"
        )
    # The store failing under the stream: `error`, its last event.
    for route in ("responses", "retrieve"):
        stream = responses_router._stream(FAILING, "key", "run_0123", "hypereyes")
        assert document.check(route, await cut_off(stream)) == ["error"]
    assert document.unmet("responses") == [] and document.unmet("retrieve") == []
