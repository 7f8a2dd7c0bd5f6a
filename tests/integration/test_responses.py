"""OpenAI's Responses API end to end, spoken by the real `openai` SDK (`client.responses`):
plain, streamed, in the background (retrieved, its stream resumed, cancelled), continued
with `previous_response_id` (branches apart, in parallel); on the whole stack as real
processes, the policy-sim keeping a log of what it was asked."""

import asyncio
import base64
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import httpx
import openai
import pytest

from demo.mosaics import HERE, MOSAICS
from hypereyes_gateway.auth import digest
from hypereyes_harness.procs import start_gateway
from hypereyes_harness.stack import Stack, stack
from hypereyes_policy_sim import requestlog
from tests.waits import eventually

MOSAIC = MOSAICS[0]  # two people: two regions, then two queries, then the answer
FINAL = {"response.completed", "response.incomplete", "response.failed"}


@pytest.fixture(scope="module")
def asked_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The policy-sim's log of its requests: what each run's policy was asked."""
    return tmp_path_factory.mktemp("policy") / "requests.jsonl"


@pytest.fixture(scope="module")
def hx(asked_log: Path) -> Iterator[Stack]:
    sim = {"SIM_TTFT_MS": "400", "SIM_REQUEST_LOG": str(asked_log)}  # 400: time to cancel
    with stack(sim_env=sim) as running:
        yield running


@pytest.fixture
async def client(hx: Stack) -> AsyncIterator[openai.AsyncOpenAI]:
    sdk = openai.AsyncOpenAI(base_url=f"{hx.gateway}/v1", api_key=hx.keys[0], max_retries=0)
    yield sdk
    await sdk.close()


def asked(question: str = MOSAIC.question, file: str = MOSAIC.file) -> Any:
    """One user message: `question` and the image `file` (the SDK's ResponseInputParam)."""
    image = base64.b64encode((HERE / file).read_bytes()).decode()
    content = [
        {"type": "input_text", "text": question},
        {"type": "input_image", "image_url": f"data:image/jpeg;base64,{image}"},
    ]
    return [{"role": "user", "content": content}]


async def test_a_response_answers_with_its_steps_usage_and_run(
    client: openai.AsyncOpenAI,
) -> None:
    response = await client.responses.create(
        model="hypereyes", input=asked(), instructions="Be brief."
    )
    assert response.status == "completed" and response.id.startswith("resp_")
    assert response.output_text and response.error is None
    reasoning, message = response.output
    assert reasoning.type == "reasoning" and message.type == "message"
    assert any("image_search: 2 regions of img_0" in s.text for s in reasoning.summary)
    usage = response.usage
    assert usage is not None and usage.input_tokens > 0
    assert usage.total_tokens == usage.input_tokens + usage.output_tokens
    assert 0 < usage.output_tokens_details.reasoning_tokens < usage.output_tokens
    run = (response.model_extra or {})["hypereyes"]
    assert run["run_id"] == "run_" + response.id.removeprefix("resp_")
    assert (run["tool_rounds"], run["tool_invocations"]) == (2, 4)
    again = await client.responses.retrieve(response.id)
    assert again.output_text == response.output_text and again.status == "completed"
    items = await client.responses.input_items.list(response.id)
    (item,) = items.data
    assert item.type == "message" and item.role == "user"
    kinds = [part.type for part in item.content]
    assert kinds == ["input_text", "input_image"]
    assert item.content[0].model_dump()["text"] == MOSAIC.question


async def test_a_streamed_response_numbers_its_events_and_ends_with_the_response(
    client: openai.AsyncOpenAI,
) -> None:
    stream = await client.responses.create(model="hypereyes", input=asked(), stream=True)
    events: list[Any] = [event async for event in stream]  # the SDK's union of event types
    assert [e.sequence_number for e in events] == list(range(len(events)))
    kinds = [e.type for e in events]
    assert kinds[:2] == ["response.created", "response.in_progress"]
    assert kinds[-1] == "response.completed"
    steps = [e.delta for e in events if e.type == "response.reasoning_summary_text.delta"]
    text = "".join(e.delta for e in events if e.type == "response.output_text.delta")
    final = events[-1].response
    assert final.output_text == text and text
    assert [s.text for s in final.output[0].summary] == steps
    assert final.usage is not None and final.usage.output_tokens > 0


async def test_a_background_response_is_queued_retrieved_and_its_stream_resumed(
    client: openai.AsyncOpenAI,
) -> None:
    queued = await client.responses.create(model="hypereyes", input=asked(), background=True)
    assert queued.status in ("queued", "in_progress") and queued.background
    stream = await client.responses.create(
        model="hypereyes", input=asked(), background=True, stream=True
    )
    first: list[Any] = []
    async for event in stream:  # read a few events, then hang up, as a client that dropped
        first.append(event)
        if len(first) == 6:
            break
    await stream.close()
    response_id = first[0].response.id
    rest = await client.responses.retrieve(response_id, stream=True, starting_after=5)
    resumed: list[Any] = [event async for event in rest]
    assert [e.sequence_number for e in resumed] == list(range(6, 6 + len(resumed)))
    assert resumed[-1].type == "response.completed"
    whole = await client.responses.retrieve(response_id, stream=True)
    replay: list[Any] = [event async for event in whole]
    assert [e.type for e in replay] == [e.type for e in first + resumed]

    async def done() -> bool:
        return (await client.responses.retrieve(queued.id)).status == "completed"

    await eventually(done, timeout_s=60, what="the background response to complete")
    finished = await client.responses.retrieve(queued.id)
    assert finished.output_text and finished.usage is not None


async def test_a_running_background_response_is_cancelled(client: openai.AsyncOpenAI) -> None:
    response = await client.responses.create(model="hypereyes", input=asked(), background=True)

    async def running() -> bool:
        return (await client.responses.retrieve(response.id)).status == "in_progress"

    await eventually(running, timeout_s=30, what="the response to be in progress")
    await client.responses.cancel(response.id)

    async def cancelled() -> bool:
        return (await client.responses.retrieve(response.id)).status == "cancelled"

    await eventually(cancelled, timeout_s=30, what="the response to be cancelled")


async def test_a_follow_up_continues_the_previous_response_with_its_image(
    hx: Stack, client: openai.AsyncOpenAI
) -> None:
    first = await client.responses.create(model="hypereyes", input=asked())
    follow = await client.responses.create(
        model="hypereyes",
        input="Which of the two flew in space?",
        previous_response_id=first.id,
    )
    assert follow.status == "completed" and follow.previous_response_id == first.id
    run_id = (follow.model_extra or {})["hypereyes"]["run_id"]
    async with httpx.AsyncClient(base_url=hx.gateway, headers=hx.headers()) as http:
        image = await http.get(f"/v1/runs/{run_id}/images/img_0")
    assert image.content == (HERE / MOSAIC.file).read_bytes()  # the session's, not resent
    # A previous output sent back as context, as the SDK's users do: its steps are skipped.
    carried: Any = [item.model_dump() for item in first.output]
    again = await client.responses.create(
        model="hypereyes", input=[*carried, {"role": "user", "content": "And the other one?"}]
    )
    assert again.status == "completed"
    with pytest.raises(openai.NotFoundError, match="to continue"):
        await client.responses.create(
            model="hypereyes", input="And then?", previous_response_id="resp_" + "0" * 32
        )
    other = openai.AsyncOpenAI(base_url=f"{hx.gateway}/v1", api_key=hx.keys[1], max_retries=0)
    with pytest.raises(openai.NotFoundError, match="another key's"):
        await other.responses.retrieve(first.id)
    await other.close()


async def test_parameters_that_change_nothing_are_named(client: openai.AsyncOpenAI) -> None:
    raw = await client.responses.with_raw_response.create(
        model="hypereyes",
        input="Who commanded STS-93?",
        store=True,
        reasoning={"effort": "low", "summary": "auto"},
        truncation="auto",
        metadata={"team": "eval"},
        tools=[],
        text={"format": {"type": "text"}},
        extra_body={"ignore_eos": False},
    )
    assert raw.parse().status == "completed"
    named = set(raw.headers["x-hypereyes-ignored-params"].split(", "))
    assert named == {"store", "reasoning", "truncation", "metadata", "tools", "text", "ignore_eos"}
    with pytest.raises(openai.BadRequestError, match="`tools` is not supported"):
        await client.responses.create(
            model="hypereyes", input="Hi?", tools=[{"type": "web_search"}]
        )


def policy_asked(log: Path, question: str) -> str:
    """The question as the policy was asked it (its context first), by the run that asked
    `question`: the first user message of each of its turns, the same every turn."""
    (user,) = {
        entry.user
        for entry in requestlog.read(log)
        if entry.user.startswith(question) or f"Question: {question}" in entry.user
    }
    return user


def exchange(question: str, response: Any, images: str = "") -> str:
    """An earlier exchange as the policy reads it in a follow-up's context."""
    return f"Q: {question}{images}\nA: {response.output_text}\n"


async def run_images(hx: Stack, client: openai.AsyncOpenAI, response: Any) -> list[bytes]:
    """The images the response's run was given, in order (its input items' URLs)."""
    (item,) = (await client.responses.input_items.list(response.id)).data
    assert item.type == "message"
    urls = [part.model_dump()["image_url"] for part in item.content if part.type == "input_image"]
    # Relative to the gateway (no GATEWAY_PUBLIC_BASE_URL here), as a client resolves them.
    assert all(url.startswith("/v1/runs/") for url in urls), urls
    async with httpx.AsyncClient(base_url=hx.gateway, headers=hx.headers()) as http:
        return [(await http.get(url)).content for url in urls]


async def test_input_items_images_are_under_the_public_base_url_never_the_requests_host(
    hx: Stack, client: openai.AsyncOpenAI
) -> None:
    response = await client.responses.create(model="hypereyes", input=asked())
    run_id = "run_" + response.id.removeprefix("resp_")
    path = f"/v1/responses/{response.id}/input_items"
    image = f"/v1/runs/{run_id}/images/img_0"
    # Unset: relative, whatever Host the client sent.
    async with httpx.AsyncClient(base_url=hx.gateway, headers=hx.headers()) as http:
        items = await http.get(path, headers={"Host": "evil.example"})
        assert items.status_code == 200 and "evil.example" not in items.text
        assert items.json()["data"][0]["content"][1]["image_url"] == image
        fetched = await http.get(image)
        assert fetched.status_code == 200
        assert fetched.content == (HERE / MOSAIC.file).read_bytes()
    # Set: under it. A second gateway on the same Redis, configured so.
    env = {
        "REDIS_URL": hx.redis_url,
        "HYPEREYES_API_KEYS": ",".join(digest(key) for key in hx.keys),
        "GATEWAY_PUBLIC_BASE_URL": "https://hx.example.com/api/",
    }
    proc, url = start_gateway(env)
    try:
        async with httpx.AsyncClient(base_url=url, headers=hx.headers()) as http:
            items = await http.get(path, headers={"Host": "evil.example"})
    finally:
        proc.stop()
    assert items.status_code == 200 and "evil.example" not in items.text
    (_, part) = items.json()["data"][0]["content"]
    assert part["image_url"] == f"https://hx.example.com/api{image}"


async def test_responses_continuing_one_response_see_its_chain_and_not_each_other(
    hx: Stack, client: openai.AsyncOpenAI, asked_log: Path
) -> None:
    pictures = [(HERE / mosaic.file).read_bytes() for mosaic in MOSAICS[:3]]
    q1, q2, q3, q4 = (f"Branch test {n}: who is this?" for n in range(1, 5))
    r1 = await client.responses.create(model="hypereyes", input=asked(q1, MOSAICS[0].file))
    # r2 and r3 both continue r1, each with an image of its own; r2 ends before r3 is asked.
    r2 = await client.responses.create(
        model="hypereyes", input=asked(q2, MOSAICS[1].file), previous_response_id=r1.id
    )
    r3 = await client.responses.create(
        model="hypereyes", input=asked(q3, MOSAICS[2].file), previous_response_id=r1.id
    )
    r4 = await client.responses.create(model="hypereyes", input=q4, previous_response_id=r2.id)
    assert all(r.status == "completed" and r.output_text for r in (r1, r2, r3, r4))
    assert (r3.previous_response_id, r4.previous_response_id) == (r1.id, r2.id)
    first = exchange(q1, r1, " (image img_0)")
    for question, other in ((q2, q3), (q3, q2)):
        seen = policy_asked(asked_log, question)
        assert other not in seen
        assert seen == f"Earlier in this conversation:\n{first}\nQuestion: {question} (image img_1)"
    assert await run_images(hx, client, r2) == [pictures[0], pictures[1]]
    assert await run_images(hx, client, r3) == [pictures[0], pictures[2]]  # not r2's
    # r4 continues r2: r1's exchange and r2's, with r2's image, and never r3's.
    seen = policy_asked(asked_log, q4)
    second = exchange(q2, r2, " (image img_1)")
    assert seen == f"Earlier in this conversation:\n{first}{second}\nQuestion: {q4}"
    assert await run_images(hx, client, r4) == [pictures[0], pictures[1]]


async def test_two_continuations_of_one_response_at_once_both_answer_in_their_own_context(
    hx: Stack, client: openai.AsyncOpenAI, asked_log: Path
) -> None:
    q1, qa, qb = "Parallel test: who is this?", "Parallel test: and A?", "Parallel test: and B?"
    r1 = await client.responses.create(model="hypereyes", input=asked(q1))
    ra, rb = await asyncio.gather(
        *(
            client.responses.create(model="hypereyes", input=q, previous_response_id=r1.id)
            for q in (qa, qb)
        )
    )
    assert ra.status == rb.status == "completed" and ra.output_text and rb.output_text
    first = exchange(q1, r1, " (image img_0)")
    for question in (qa, qb):
        seen = policy_asked(asked_log, question)
        assert seen == f"Earlier in this conversation:\n{first}\nQuestion: {question}"


async def test_only_an_ended_response_of_the_responses_api_is_continued(
    client: openai.AsyncOpenAI,
) -> None:
    # Its run takes three turns of at least 400 ms: it is queued or running when continued.
    running = await client.responses.create(model="hypereyes", input=asked(), background=True)
    with pytest.raises(openai.ConflictError, match="still being answered") as busy:
        await client.responses.create(
            model="hypereyes", input="And then?", previous_response_id=running.id
        )
    assert busy.value.param == "previous_response_id"
    await client.responses.cancel(running.id)
    chat = await client.chat.completions.create(
        model="hypereyes", messages=[{"role": "user", "content": "Who commanded STS-93?"}]
    )
    run_id = (chat.model_extra or {})["hypereyes"]["run_id"]
    with pytest.raises(openai.BadRequestError, match="/v1/chat/completions, not /v1/responses"):
        await client.responses.create(
            model="hypereyes",
            input="And then?",
            previous_response_id="resp_" + run_id.removeprefix("run_"),
        )
