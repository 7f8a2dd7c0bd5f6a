"""OpenAI's Responses API end to end, spoken by the real `openai` SDK (`client.responses`):
plain, streamed, in the background (retrieved, its stream resumed, cancelled), continued
with `previous_response_id`; on the whole stack as real processes."""

import base64
from collections.abc import AsyncIterator, Iterator
from typing import Any

import httpx
import openai
import pytest

from demo.mosaics import HERE, MOSAICS
from tests.stack import Stack, stack
from tests.waits import eventually

MOSAIC = MOSAICS[0]  # two people: two regions, then two queries, then the answer
FINAL = {"response.completed", "response.incomplete", "response.failed"}


@pytest.fixture(scope="module")
def hx() -> Iterator[Stack]:
    with stack(sim_env={"SIM_TTFT_MS": "400"}) as running:  # long enough to cancel a run
        yield running


@pytest.fixture
async def client(hx: Stack) -> AsyncIterator[openai.AsyncOpenAI]:
    sdk = openai.AsyncOpenAI(base_url=f"{hx.gateway}/v1", api_key=hx.keys[0], max_retries=0)
    yield sdk
    await sdk.close()


def asked(question: str = MOSAIC.question) -> Any:  # the SDK's ResponseInputParam
    image = base64.b64encode((HERE / MOSAIC.file).read_bytes()).decode()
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
