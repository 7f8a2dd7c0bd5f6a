"""The gateway end to end: real processes (Redis, adapter, policy-sim, worker, gateway) and
real clients — httpx for `/v1/ask`, the `openai` SDK for the OpenAI-compatible API."""

import asyncio
import base64
import io
import json
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any
from unittest.mock import ANY

import httpx
import openai
import pytest
from PIL import Image
from redis.asyncio import Redis

from demo.mosaics import HERE, MOSAICS
from hypereyes.images import crop_box, crop_source, decode_image
from hypereyes_harness.stack import Stack, stack
from hypereyes_orchestrator.client import OrchestratorClient
from hypereyes_orchestrator.store import run_key
from tests.waits import eventually

MOSAIC = MOSAICS[0]  # two people


@pytest.fixture(scope="module")
def hx() -> Iterator[Stack]:
    with stack() as running:
        yield running


@pytest.fixture
async def http(hx: Stack) -> AsyncIterator[httpx.AsyncClient]:
    async with httpx.AsyncClient(base_url=hx.gateway, headers=hx.headers(), timeout=60) as c:
        yield c


def jpeg() -> bytes:
    return (HERE / MOSAIC.file).read_bytes()


def data_url() -> str:
    return "data:image/jpeg;base64," + base64.b64encode(jpeg()).decode()


def sse_events(text: str) -> list[dict[str, Any]]:
    events = []
    for block in text.split("\n\n"):
        fields: dict[str, Any] = {}
        for line in block.splitlines():
            name, _, value = line.partition(": ")
            if name in ("id", "event", "data"):
                fields[name] = value
        if "data" in fields:
            fields["data"] = json.loads(fields["data"])
            events.append(fields)
    return events


async def test_ask_answers_with_usage_rounds_latency_and_a_session(http: httpx.AsyncClient) -> None:
    body = {"question": MOSAIC.question, "images": [{"data": data_url()}]}
    response = await http.post("/v1/ask", json=body)
    assert response.status_code == 200, response.text
    answer = response.json()
    assert answer["status"] == "completed" and answer["answer"]
    assert answer["tool_rounds"] == 2 and answer["tool_invocations"] == 4
    usage = answer["usage"]
    assert usage["total_tokens"] == usage["prompt_tokens"] + usage["completion_tokens"] > 0
    assert set(answer["latency_ms"]) == {"total", "queue", "policy", "tools", "overhead"}
    assert answer["session_id"].startswith("sess_") and "trajectory" not in answer
    assert response.headers["location"] == f"/v1/runs/{answer['id']}"
    run = (await http.get(f"/v1/runs/{answer['id']}", params={"trajectory": "true"})).json()
    assert run["answer"] == answer["answer"] and len(run["trajectory"]) == 3


async def test_ask_takes_a_multipart_form(http: httpx.AsyncClient) -> None:
    files = {"image": ("two_people.jpg", jpeg(), "image/jpeg")}
    form = {"question": MOSAIC.question, "options": json.dumps({"include_trajectory": True})}
    response = await http.post("/v1/ask", files=files, data=form)
    assert response.status_code == 200, response.text
    answer = response.json()
    assert answer["status"] == "completed" and len(answer["trajectory"]) == 3


async def test_ask_streams_events_and_a_reconnect_continues_after_the_last_id(
    http: httpx.AsyncClient,
) -> None:
    body = {"question": MOSAIC.question, "images": [{"data": data_url()}]}
    response = await http.post("/v1/ask", json=body, headers={"Accept": "text/event-stream"})
    assert response.headers["content-type"].startswith("text/event-stream")
    queued, *events = sse_events(response.text)
    run_id = response.headers["x-run-id"]
    # The body names its run first (no id: not one of the run's events), for resuming.
    assert queued["event"] == "run.queued" and "id" not in queued
    assert queued["data"] == {"id": run_id, "session_id": ANY, "status": "queued"}
    kinds = [e["event"] for e in events]
    assert kinds[0] == "run.started" and kinds[-1] == "run.finished"
    assert {"model.output", "tool.started", "tool.finished", "answer"} <= set(kinds)
    assert all(e.get("id") for e in events)
    final = events[-1]["data"]
    assert final["status"] == "completed" and final["answer"] and final["usage"]
    assert final["session_id"] == queued["data"]["session_id"]
    again = await http.get(f"/v1/runs/{run_id}/events", headers={"Last-Event-ID": events[2]["id"]})
    assert [e["id"] for e in sse_events(again.text)] == [e["id"] for e in events[3:]]
    # What a browser's EventSource sends once the server closed a finished stream: its last
    # id. The stream ends at once, with nothing; so it does from any id past the end.
    ends = 10  # seconds: a stream that never ended would be cut by the client's timeout
    for last in (events[-1]["id"], "18446744073709551615-18446744073709551615"):
        resumed = await http.get(
            f"/v1/runs/{run_id}/events", headers={"Last-Event-ID": last}, timeout=ends
        )
        assert resumed.status_code == 200 and sse_events(resumed.text) == []


@pytest.fixture(scope="module")
def slow_hx() -> Iterator[Stack]:
    """A policy that takes a minute a turn: a run runs until it is cancelled."""
    with stack(sim_env={"SIM_TTFT_MS": "60000"}) as running:
        yield running


async def test_a_running_runs_stream_resumed_from_past_its_end_ends_with_the_run(
    slow_hx: Stack,
) -> None:
    past = "18446744073709551615-18446744073709551615"  # no id the run has written, nor will
    headers = slow_hx.headers()
    async with httpx.AsyncClient(base_url=slow_hx.gateway, headers=headers, timeout=30) as http:
        body = {"question": "What is Hubble?", "options": {"stream": True}}
        async with http.stream("POST", "/v1/ask", json=body) as asked:
            run_id = asked.headers["x-run-id"]
            async for line in asked.aiter_lines():
                if line == "event: turn.started":  # turn 0 waits on the policy
                    break
            after = {"Last-Event-ID": past}
            async with http.stream("GET", f"/v1/runs/{run_id}/events", headers=after) as resumed:
                assert resumed.status_code == 200
                cancelled = await http.post(f"/v1/runs/{run_id}/cancel")
                assert cancelled.json()["status"] == "running"
                # The run ends within a heartbeat; a stream that didn't would run into this.
                text = (await asyncio.wait_for(resumed.aread(), timeout=20)).decode()
    # Nothing past that id, then the end: as when resuming from it once the run had ended.
    assert sse_events(text) == []


async def test_a_follow_up_reuses_the_sessions_images_and_answers(
    http: httpx.AsyncClient, runs: OrchestratorClient
) -> None:
    first = (
        await http.post(
            "/v1/ask", json={"question": MOSAIC.question, "images": [{"data": data_url()}]}
        )
    ).json()
    follow = {"question": "And who is on the right?", "session_id": first["session_id"]}
    second = (await http.post("/v1/ask", json=follow)).json()
    assert second["status"] == "completed" and second["session_id"] == first["session_id"]
    request = (await runs.get(second["id"])).request
    assert request.images == (await runs.get(first["id"])).request.images  # not re-uploaded
    assert request.question.startswith("Earlier in this conversation:\nQ: " + MOSAIC.question)
    assert f"A: {first['answer']}" in request.question
    assert request.question.endswith("Question: And who is on the right?")
    # Earlier questions name the images they brought, and so does a follow-up's with new
    # ones: "this one" stays with its picture.
    assert "Q: " + MOSAIC.question + " (image img_0)\n" in request.question
    photo = base64.b64encode((HERE / MOSAICS[1].file).read_bytes()).decode()
    with_new = {**follow, "question": "And this one?", "images": [{"data": photo}]}
    third = (await http.post("/v1/ask", json=with_new)).json()
    assert (await runs.get(third["id"])).request.question.endswith(
        "Question: And this one? (image img_1)"
    )


async def test_concurrent_follow_ups_lose_nothing_and_a_busy_session_says_so(
    hx: Stack, http: httpx.AsyncClient, runs: OrchestratorClient
) -> None:
    first = (
        await http.post(
            "/v1/ask", json={"question": MOSAIC.question, "images": [{"data": data_url()}]}
        )
    ).json()
    session = first["session_id"]
    pictures = [(HERE / m.file).read_bytes() for m in MOSAICS]

    async def follow_up(n: int) -> httpx.Response:
        image = "data:image/jpeg;base64," + base64.b64encode(pictures[n % 3]).decode()
        body = {"question": f"And {n}?", "session_id": session, "images": [{"data": image}]}
        return await http.post("/v1/ask", json=body)

    answers = await asyncio.gather(*(follow_up(n) for n in range(4)))
    accepted = [a.json() for a in answers if a.status_code == 200]
    refused = [a.json() for a in answers if a.status_code != 200]
    assert accepted and all(a.status_code in (200, 409) for a in answers)
    assert all("still being answered" in r["error"]["message"] for r in refused)
    # Every accepted follow-up is in the session, nothing lost to a racing write.
    redis = Redis.from_url(hx.redis_url)
    try:
        stored = json.loads(await redis.get(f"hx:session:{session}") or b"{}")
    finally:
        await redis.aclose()
    assert [run for _, run in stored["runs"]] == [first["id"], *(a["id"] for a in accepted)]
    assert len(stored["images"]) == 1 + len(accepted)
    # (A follow-up while a question runs: test_gateway_limits.py, whose policy is slow.)


async def test_a_sessions_images_count_in_the_pixel_budget_of_its_follow_ups(
    http: httpx.AsyncClient,
) -> None:
    out = io.BytesIO()
    Image.new("1", (6000, 5000)).save(out, "PNG")  # 30 M pixels in a few kB
    big = "data:image/png;base64," + base64.b64encode(out.getvalue()).decode()
    first = await http.post("/v1/ask", json={"question": "What is it?", "images": [{"data": big}]})
    assert first.status_code == 200, first.text
    session = first.json()["session_id"]
    follow = {"question": "And these?", "session_id": session, "images": [{"data": big}] * 2}
    refused = await http.post("/v1/ask", json=follow)
    assert refused.status_code == 422  # 90 M pixels for the run, over 80 M
    assert "the run's images (a session's and this request's) are over" in refused.text


def rss_mb(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return (
        int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmRSS")))
        / 1024
    )


async def test_big_images_leave_no_memory_behind_in_the_gateway_or_the_worker(
    hx: Stack, http: httpx.AsyncClient
) -> None:
    out = io.BytesIO()
    Image.new("1", (6324, 6324)).save(out, "PNG")  # 40 M pixels (the per-image limit) in kB
    big = {"data": "data:image/png;base64," + base64.b64encode(out.getvalue()).decode()}
    worker, gateway = (p.popen.pid for p in hx.procs if p.name in ("orchestrator", "gateway"))
    before = {pid: rss_mb(pid) for pid in (worker, gateway)}
    body = {"question": "What is it?", "images": [big, big]}  # the run's budget: 80 M pixels
    answers = await asyncio.gather(*(http.post("/v1/ask", json=body) for _ in range(4)))
    assert [a.status_code for a in answers] == [200] * 4
    # Each decoded image held 120 MB: 960 MB in all passed through each process. What they
    # hold once the runs are over is what they held before, give or take.
    growth: dict[int, float] = {}

    async def released() -> bool:
        growth.update({pid: rss_mb(pid) - mb for pid, mb in before.items()})
        return all(grown < 150 for grown in growth.values())

    try:
        await eventually(released, timeout_s=20, what="the images' memory to be released")
    except TimeoutError:
        raise AssertionError(f"still held, MB over before: {growth}") from None


async def test_runs_and_sessions_belong_to_their_key(hx: Stack, http: httpx.AsyncClient) -> None:
    mine = (await http.post("/v1/ask", json={"question": "What is Hubble?"})).json()
    other = hx.headers(1)
    for method, path in [
        ("GET", f"/v1/runs/{mine['id']}"),
        ("GET", f"/v1/runs/{mine['id']}/events"),
        ("POST", f"/v1/runs/{mine['id']}/cancel"),
    ]:
        response = await http.request(method, path, headers=other)
        assert (
            response.status_code == 404 and "another key's" in response.json()["error"]["message"]
        )
    theirs = await http.post(
        "/v1/ask", json={"question": "And?", "session_id": mine["session_id"]}, headers=other
    )
    assert theirs.status_code == 404 and theirs.json()["error"]["param"] == "session_id"


async def test_cancelling_a_finished_run_changes_nothing(http: httpx.AsyncClient) -> None:
    # A running run is cancelled in test_gateway_limits.py, whose policy is slow enough.
    done = (await http.post("/v1/ask", json={"question": "What is Hubble?"})).json()
    cancelled = await http.post(f"/v1/runs/{done['id']}/cancel")
    assert cancelled.status_code == 200 and cancelled.json()["status"] == "completed"  # too late
    assert cancelled.json()["answer"] == done["answer"]


def openai_client(hx: Stack, key: int = 0) -> openai.AsyncOpenAI:
    return openai.AsyncOpenAI(base_url=f"{hx.gateway}/v1", api_key=hx.keys[key], max_retries=0)


async def test_a_chats_earlier_messages_are_cleaned_and_bounded_before_they_count(
    hx: Stack, http: httpx.AsyncClient, runs: OrchestratorClient
) -> None:
    redis = Redis.from_url(hx.redis_url)
    try:

        async def budgets() -> dict[bytes, Any]:
            return {k: await redis.get(k) async for k in redis.scan_iter("hx:limit:rpm:*")}

        before = await budgets()
        long = [{"role": "user", "content": "x" * 20_000}, {"role": "assistant", "content": "y"}]
        body = {"model": "hypereyes", "messages": [*long, {"role": "user", "content": "Q?"}]}
        refused = await http.post("/v1/chat/completions", json=body)
        assert refused.status_code == 400 and "the limit is 16,000" in refused.text
        assert await budgets() == before  # not counted against the key
    finally:
        await redis.aclose()
    # A lone surrogate in an earlier message (JSON allows the escape) is cleaned, as one in
    # the question is, instead of failing the run's submission.
    raw = (
        '{"model": "hypereyes", "messages": [{"role": "user", "content": "Who is \\ud800?"},'
        ' {"role": "assistant", "content": "Nobody."},'
        ' {"role": "user", "content": "What is Hubble?"}]}'
    )
    headers = {"Content-Type": "application/json"}
    answered = await http.post("/v1/chat/completions", content=raw, headers=headers)
    assert answered.status_code == 200, answered.text
    run = await runs.get(answered.json()["hypereyes"]["run_id"])
    question = run.request.question
    assert "Q: Who is \ufffd" in question and "?\nA: Nobody." in question
    assert question.encode()  # nothing left that UTF-8 can't carry


async def test_openai_sdk_models_and_a_completion_with_reasoning(hx: Stack) -> None:
    client = openai_client(hx)
    models = await client.models.list()
    assert [m.id for m in models.data] == ["hypereyes"]
    completion = await client.chat.completions.create(
        model="hypereyes",
        messages=[
            {"role": "system", "content": "You are helpful."},
            {
                "role": "user",
                "content": [
                    {"type": "text", "text": MOSAIC.question},
                    {"type": "image_url", "image_url": {"url": data_url()}},
                ],
            },
        ],
    )
    message = completion.choices[0].message
    assert message.content and completion.choices[0].finish_reason == "stop"
    reasoning = (message.model_extra or {})["reasoning_content"]
    assert "→ image_search: 2 regions of img_0" in reasoning and "img_1:" in reasoning
    assert completion.usage is not None and completion.usage.total_tokens > 0
    extra = completion.model_extra or {}
    assert extra["hypereyes"]["tool_rounds"] == 2 and extra["hypereyes"]["run_id"]
    await client.close()


async def test_openai_sdk_streams_reasoning_then_content_then_usage(hx: Stack) -> None:
    client = openai_client(hx)
    stream = await client.chat.completions.create(
        model="hypereyes",
        messages=[
            {
                "role": "user",
                "content": [
                    {"type": "text", "text": MOSAIC.question},
                    {"type": "image_url", "image_url": {"url": f"{hx.images}/two_people.jpg"}},
                ],
            }
        ],
        stream=True,
        stream_options={"include_usage": True},
    )
    reasoning, content, finish, usage = "", "", None, None
    async for chunk in stream:
        if chunk.usage is not None:
            usage = chunk.usage
        for choice in chunk.choices:
            delta = choice.delta
            reasoning += (delta.model_extra or {}).get("reasoning_content") or ""
            content += delta.content or ""
            finish = choice.finish_reason or finish
    assert "image_search" in reasoning and content and finish == "stop"
    assert usage is not None and usage.prompt_tokens > 0
    await client.close()


async def test_parameters_that_change_nothing_are_accepted_ignored_and_named(hx: Stack) -> None:
    """What GuideLLM, LangChain and the like send: OpenAI's parameters the agent does not
    use, vLLM's sampling extensions, a field neither has; as vLLM, accepted and named."""
    client = openai_client(hx)
    raw = await client.chat.completions.with_raw_response.create(
        model="hypereyes",
        messages=[{"role": "user", "content": "Who commanded STS-93?"}],
        stop=None,
        n=1,
        presence_penalty=0.5,
        frequency_penalty=0.1,
        logprobs=False,
        parallel_tool_calls=False,
        store=False,
        service_tier="auto",
        prompt_cache_key="k",
        safety_identifier="user-1",
        reasoning_effort="low",
        user="someone",
        tools=[],
        response_format={"type": "text"},
        extra_body={"ignore_eos": False, "top_k": 20, "min_p": 0.1, "beam": 4},
    )
    completion = raw.parse()
    assert completion.choices[0].message.content
    named = raw.headers["x-hypereyes-ignored-params"].split(", ")
    assert named == sorted(named)
    expected = {"presence_penalty", "frequency_penalty", "parallel_tool_calls", "store"}
    expected |= {"service_tier", "prompt_cache_key", "safety_identifier", "reasoning_effort"}
    expected |= {"user", "tools", "response_format", "ignore_eos", "top_k", "min_p", "beam"}
    assert set(named) == expected  # `stop: null` asks for nothing: not named
    plain = await client.chat.completions.with_raw_response.create(
        model="hypereyes", messages=[{"role": "user", "content": "Who commanded STS-93?"}]
    )
    assert "x-hypereyes-ignored-params" not in plain.headers
    await client.close()


async def test_health_is_there_under_vllms_name_too(hx: Stack) -> None:
    async with httpx.AsyncClient(base_url=hx.gateway) as client:
        for path in ("/health", "/healthz"):
            response = await client.get(path)
            assert response.status_code == 200 and response.json() == {"status": "ok"}


async def test_openai_sdk_errors_are_openai_errors(hx: Stack) -> None:
    client = openai_client(hx)
    with pytest.raises(openai.BadRequestError, match="`tools` is not supported"):
        await client.chat.completions.create(
            model="hypereyes",
            messages=[{"role": "user", "content": "Hi?"}],
            tools=[{"type": "function", "function": {"name": "f", "parameters": {}}}],
        )
    with pytest.raises(openai.BadRequestError, match="`n` > 1"):
        await client.chat.completions.create(
            model="hypereyes", messages=[{"role": "user", "content": "Hi?"}], n=2
        )
    with pytest.raises(openai.NotFoundError, match="does not exist"):
        await client.chat.completions.create(
            model="gpt-4o", messages=[{"role": "user", "content": "Hi?"}]
        )
    bad = openai.AsyncOpenAI(base_url=f"{hx.gateway}/v1", api_key="wrong", max_retries=0)
    with pytest.raises(openai.AuthenticationError):
        await bad.models.list()
    await client.close()
    await bad.close()


async def test_health_metrics_and_the_openapi_document(hx: Stack) -> None:
    async with httpx.AsyncClient(base_url=hx.gateway) as c:
        assert (await c.get("/healthz")).status_code == 200
        ready = await c.get("/readyz")
        assert ready.status_code == 200 and ready.json()["workers"] == 1
        metrics = (await c.get("/metrics")).text
        assert 'hypereyes_gateway_requests_total{code="200",route="/v1/ask"}' in metrics
        spec = (await c.get("/openapi.json")).json()
    ask = spec["paths"]["/v1/ask"]["post"]
    assert set(ask["requestBody"]["content"]) == {"application/json", "multipart/form-data"}
    assert {"/v1/runs/{run_id}", "/v1/runs/{run_id}/events", "/v1/chat/completions"} <= set(
        spec["paths"]
    )
    chat = spec["paths"]["/v1/chat/completions"]["post"]["requestBody"]["content"]
    assert chat["application/json"]["schema"] == {"$ref": "#/components/schemas/ChatRequest"}
    assert {"model", "messages", "stream"} <= set(
        spec["components"]["schemas"]["ChatRequest"]["properties"]
    )


def counted(metrics: str, route: str, code: int) -> float:
    """`hypereyes_gateway_requests_total` for one route and code, as /metrics shows it."""
    sample = f'hypereyes_gateway_requests_total{{code="{code}",route="{route}"}} '
    lines = [line for line in metrics.splitlines() if line.startswith(sample)]
    return float(lines[0].removeprefix(sample)) if lines else 0.0


async def test_an_unhandled_error_is_a_500_without_a_traceback_and_counted_as_one(
    hx: Stack, http: httpx.AsyncClient
) -> None:
    # GatewayErrors (deploy/prometheus/rules) reads code=~"5.." of this counter: a request
    # that raised must be there, as the 500 the client got.
    answer = (await http.post("/v1/ask", json={"question": "What is Hubble?"})).json()
    redis = Redis.from_url(hx.redis_url)
    try:  # a record the gateway can't read: a bug's 500, reached through the real app
        await redis.hset(run_key(answer["id"]), "request", "{not json")
    finally:
        await redis.aclose()
    route = "/v1/runs/{run_id}"
    before = counted((await http.get("/metrics")).text, route, 500)
    response = await http.get(f"/v1/runs/{answer['id']}")
    assert response.status_code == 500
    assert response.json() == {
        "error": {
            "type": "internal_error",
            "message": "internal error; the service's log has the details",
        }
    }
    assert "Traceback" not in response.text and "ValidationError" not in response.text
    # A new connection: uvicorn closes the one whose request raised, once it is answered.
    async with httpx.AsyncClient(base_url=hx.gateway) as fresh:
        assert counted((await fresh.get("/metrics")).text, route, 500) == before + 1


async def test_the_runs_images_inputs_as_sent_crops_cut_as_the_worker_cut_them(
    hx: Stack, http: httpx.AsyncClient
) -> None:
    body = {"question": MOSAIC.question, "images": [{"data": data_url()}]}
    response = await http.post("/v1/ask", json=body, headers={"Accept": "text/event-stream"})
    run_id = response.headers["x-run-id"]
    regions = [
        (event["data"]["image_id"], region)
        for event in sse_events(response.text)
        if event["event"] == "tool.started"
        for region in event["data"]["regions"] or []
    ]
    assert len(regions) == len(MOSAIC.pictures)
    first = await http.get(f"/v1/runs/{run_id}/images/img_0")
    assert first.status_code == 200 and first.content == jpeg()
    assert first.headers["content-type"] == "image/jpeg"
    assert "private" in first.headers["cache-control"]
    source = crop_source(decode_image(jpeg()).image)
    for parent, region in regions:
        assert parent == "img_0"
        crop = await http.get(f"/v1/runs/{run_id}/images/{region['image_id']}")
        assert crop.status_code == 200 and crop.headers["content-type"] == "image/png"
        expected = crop_box(source, region["box"])
        assert Image.open(io.BytesIO(crop.content)).tobytes() == expected.tobytes()
    missing = await http.get(f"/v1/runs/{run_id}/images/img_99")
    assert missing.status_code == 404 and "no image img_99" in missing.json()["error"]["message"]
    assert (await http.get(f"/v1/runs/{run_id}/images/first")).status_code == 422
    # Another key's run is no run of this key's, its images included.
    other = await http.get(f"/v1/runs/{run_id}/images/img_0", headers=hx.headers(1))
    assert other.status_code == 404


async def test_runs_lists_the_keys_own_runs_newest_first(
    hx: Stack, http: httpx.AsyncClient
) -> None:
    asked = []
    for question in ("Who is on the left?", "And on the right?"):
        body = {"question": question, "images": [{"data": data_url()}]}
        asked.append((await http.post("/v1/ask", json=body)).json())
    listed = (await http.get("/v1/runs", params={"limit": 2})).json()["runs"]
    assert [run["id"] for run in listed] == [asked[1]["id"], asked[0]["id"]]
    assert listed[0]["question"] == "And on the right?"
    assert listed[0]["status"] == "completed" and listed[0]["answer"] == asked[1]["answer"]
    assert listed[0]["created_at"] <= listed[0]["finished_at"]
    others = (await http.get("/v1/runs", headers=hx.headers(2))).json()["runs"]
    assert not {run["id"] for run in others} & {run["id"] for run in asked}
    too_many = await http.get("/v1/runs", params={"limit": 101})
    assert too_many.status_code == 422 and "limit" in too_many.text
