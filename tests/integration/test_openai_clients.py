"""The OpenAI ecosystem's clients as their users run them, each asking about an image on
the whole stack: LangChain's `ChatOpenAI` (chat completions, plain and streamed) and the
OpenAI Agents SDK (its Responses model). No request here is written by hand."""

import base64
from collections.abc import Iterator
from typing import Any

import openai
import pytest
from agents import Agent, OpenAIResponsesModel, Runner, set_tracing_disabled
from langchain_core.messages import HumanMessage
from langchain_openai import ChatOpenAI

from demo.mosaics import HERE, MOSAICS
from hypereyes_harness.stack import Stack, stack

MOSAIC = MOSAICS[0]
IMAGE = "data:image/jpeg;base64," + base64.b64encode((HERE / MOSAIC.file).read_bytes()).decode()


@pytest.fixture(scope="module")
def hx() -> Iterator[Stack]:
    with stack() as running:
        yield running


def question() -> HumanMessage:
    return HumanMessage(
        content=[
            {"type": "text", "text": MOSAIC.question},
            {"type": "image_url", "image_url": {"url": IMAGE}},
        ]
    )


async def test_langchain_chat_openai_asks_about_an_image_plain_and_streamed(hx: Stack) -> None:
    llm = ChatOpenAI(
        model="hypereyes", base_url=f"{hx.gateway}/v1", api_key=hx.keys[0], max_retries=0
    )
    answer = await llm.ainvoke([question()])
    assert isinstance(answer.content, str) and "Eileen Collins" in answer.content
    usage = answer.usage_metadata
    assert usage is not None and usage["input_tokens"] > 0 and usage["output_tokens"] > 0
    streamed = ""
    async for chunk in llm.astream([question()]):
        streamed += chunk.content if isinstance(chunk.content, str) else ""
    assert streamed == answer.content


async def test_the_openai_agents_sdk_runs_an_agent_on_the_responses_api(hx: Stack) -> None:
    set_tracing_disabled(True)  # its traces would go to OpenAI's platform
    client = openai.AsyncOpenAI(base_url=f"{hx.gateway}/v1", api_key=hx.keys[0], max_retries=0)
    agent = Agent(
        name="HyperEyes",
        instructions="Answer the question about the image.",
        model=OpenAIResponsesModel(model="hypereyes", openai_client=client),
    )
    content = [
        {"type": "input_text", "text": MOSAIC.question},
        {"type": "input_image", "image_url": IMAGE, "detail": "auto"},
    ]
    asked: Any = [{"role": "user", "content": content}]  # the SDK's TypedDicts, as JSON
    result = await Runner.run(agent, input=asked)
    assert "Eileen Collins" in str(result.final_output)
    (response,) = result.raw_responses
    assert response.usage.input_tokens > 0 and response.response_id
    streamed = Runner.run_streamed(agent, input=asked)
    kinds = {event.type async for event in streamed.stream_events()}
    assert "raw_response_event" in kinds
    assert streamed.final_output == result.final_output
    await client.close()
