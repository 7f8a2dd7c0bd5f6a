"""The OpenAI layer's serving modules fed lists of run events, as vLLM's
`test_serving_chat.py` feeds its serving layer: the chat completion's chunks and the
Responses stream's events, in order, each one read back by the `openai` SDK's own models;
a stream cut off; a Responses stream resumed after a sequence number. No process, no
Redis: what the routers hand them is an iterator of events and the run's record."""

import json
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import pytest
from openai.types.chat import ChatCompletionChunk
from openai.types.responses import ResponseStreamEvent
from pydantic import TypeAdapter

from hypereyes_api.events import ModelOutput, RunEvent, RunFinished, RunStarted, ToolCall
from hypereyes_api.runs import RunInfo, RunRequest, RunResult, TurnRecord
from hypereyes_gateway import steps
from hypereyes_gateway.openai.chat.serving import RunCompletion, chunks
from hypereyes_gateway.openai.responses.serving import EventLog, RunResponse, response_events
from hypereyes_orchestrator.client import TooSlow

RUN_ID = "run_" + "0" * 32
ANSWER = "It is Ada Lovelace."
LOOK = ModelOutput(
    turn=0,
    text="<reason>look</reason><tool_call>…</tool_call>",
    kind="tool_calls",
    reason="Look her up.",
    tool_calls=[ToolCall(name="text_search", arguments={"input": ["Ada Lovelace"]})],
    finish_reason="stop",
    prompt_tokens=900,
    completion_tokens=40,
)
SAY = ModelOutput(
    turn=1,
    text=f"<reason>found</reason><answer>{ANSWER}</answer>",
    kind="answer",
    reason="Found her.",
    answer=ANSWER,
    finish_reason="stop",
    prompt_tokens=1200,
    completion_tokens=20,
)


def _turn(output: ModelOutput) -> TurnRecord:
    return TurnRecord(
        index=output.turn,
        raw=output.text,
        kind=output.kind,
        finish_reason=output.finish_reason,
        prompt_tokens=output.prompt_tokens,
        completion_tokens=output.completion_tokens,
        policy_ms=500.0,
    )


def _result() -> RunResult:
    empty = RunResult.empty("completed", "")
    usage = empty.usage.model_copy(update={"prompt_tokens": 2100, "completion_tokens": 60})
    return empty.model_copy(
        update={
            "error": None,
            "answer": ANSWER,
            "usage": usage,
            "tool_rounds": 1,
            "tool_invocations": 1,
            "trajectory": [_turn(LOOK), _turn(SAY)],
        }
    )


def _info(result: RunResult | None) -> RunInfo:
    return RunInfo(
        id=RUN_ID,
        status=result.status if result else "queued",
        request=RunRequest(question="Who is this?", images=[]),
        attempts=1,
        turns=2 if result else 0,
        created_at=0.0,
        result=result,
    )


def _events() -> list[RunEvent]:
    finished = RunFinished.model_validate(_result(), from_attributes=True)
    data = [RunStarted(attempt=1, worker="w", turn=0), LOOK, SAY, finished]
    return [RunEvent(id=f"{n}-0", data=event) for n, event in enumerate(data, 1)]


async def _played(events: list[RunEvent], *, fail: bool = False) -> AsyncIterator[RunEvent | bytes]:
    """The events, with a keep-alive comment among them; `fail`: then cut off (read too
    slowly) instead of ending."""
    yield events[0]
    yield b": ping\n\n"
    for event in events[1:]:
        yield event
    if fail:
        raise TooSlow


def _records(infos: list[RunInfo]) -> Callable[[], Awaitable[RunInfo]]:
    """The run's record as each read finds it: `infos` in turn, the last one after."""

    async def read() -> RunInfo:
        return infos.pop(0) if len(infos) > 1 else infos[0]

    return read


def _data(frames: list[bytes]) -> list[Any]:
    """Each frame's data (JSON, or `[DONE]`); keep-alive comments left out."""
    found = []
    for frame in b"".join(frames).decode().split("\n\n"):
        lines = [line[5:].strip() for line in frame.splitlines() if line.startswith("data:")]
        if lines:
            text = "\n".join(lines)
            found.append(text if text == "[DONE]" else json.loads(text))
    return found


async def _all(stream: AsyncIterator[bytes]) -> list[bytes]:
    return [frame async for frame in stream]


async def test_a_chat_streams_the_role_each_step_the_answer_its_finish_and_usage() -> None:
    events = _events()
    completion = RunCompletion(RUN_ID, "hypereyes", None)
    frames = await _all(chunks(completion, _played(events), _records([_info(_result())]), True))
    assert b": ping\n\n" in frames  # the keep-alive passed on as it came
    *sent, done = _data(frames)
    assert done == "[DONE]"
    parsed = [ChatCompletionChunk.model_validate(chunk) for chunk in sent]
    assert {chunk.id for chunk in parsed} == {"chatcmpl-" + "0" * 32}
    first, *reasoning, content, finish, usage = parsed
    assert first.choices[0].delta.role == "assistant"
    described = [steps.describe(event) for event in events]
    # `reasoning_content` is vLLM's and DeepSeek's, not in OpenAI's model: an extra there.
    said = [(c.choices[0].delta.model_extra or {}).get("reasoning_content") for c in reasoning]
    assert said == [text for text in described if text]
    assert content.choices[0].delta.content == ANSWER
    assert finish.choices[0].finish_reason == "stop"
    assert usage.choices == [] and usage.usage is not None
    assert (usage.usage.prompt_tokens, usage.usage.completion_tokens) == (2100, 60)


async def test_a_chat_without_usage_and_with_max_tokens_ends_at_its_length() -> None:
    completion = RunCompletion(RUN_ID, "hypereyes", 2)  # 2 tokens: about 8 characters
    frames = await _all(chunks(completion, _played(_events()), _records([_info(_result())]), False))
    *sent, done = _data(frames)
    content, finish = (ChatCompletionChunk.model_validate(c) for c in sent[-2:])
    assert content.choices[0].delta.content == ANSWER[:8]
    assert finish.choices[0].finish_reason == "length" and done == "[DONE]"


async def test_a_chat_cut_off_ends_with_an_error_then_done() -> None:
    completion = RunCompletion(RUN_ID, "hypereyes", None)
    stream = chunks(completion, _played(_events()[:2], fail=True), _records([_info(None)]), True)
    *sent, error, done = _data(await _all(stream))
    assert done == "[DONE]"
    assert error["error"]["type"] == "server_error" and RUN_ID in error["error"]["message"]
    assert all(ChatCompletionChunk.model_validate(chunk) for chunk in sent)


def _responses(frames: list[bytes]) -> list[Any]:
    adapter: TypeAdapter[Any] = TypeAdapter(ResponseStreamEvent)
    return [adapter.validate_python(event) for event in _data(frames)]


def _response(starting_after: int = -1) -> AsyncIterator[bytes]:
    """The Responses stream of the whole run: its record read queued, then ended."""
    records = _records([_info(None), _info(_result())])
    return response_events(RUN_ID, "hypereyes", _played(_events()), records, starting_after)


async def test_a_response_streams_its_states_its_steps_and_its_answer_numbered() -> None:
    events = _responses(await _all(_response()))
    assert [event.sequence_number for event in events] == list(range(len(events)))
    kinds = [event.type for event in events]
    assert kinds[:3] == ["response.created", "response.in_progress", "response.output_item.added"]
    assert kinds.count("response.reasoning_summary_text.delta") == 2  # one per step
    assert kinds[-1] == "response.completed"
    (delta,) = [event for event in events if event.type == "response.output_text.delta"]
    assert delta.delta == ANSWER
    final = events[-1].response
    assert final.status == "completed" and final.output_text == ANSWER
    assert final.id == "resp_" + "0" * 32


async def test_a_response_resumed_after_n_sends_what_came_after_with_the_same_numbers() -> None:
    whole = _responses(await _all(_response()))
    resumed = _responses(await _all(_response(starting_after=4)))
    assert [e.model_dump() for e in resumed] == [e.model_dump() for e in whole[5:]]


async def test_a_response_cut_off_ends_with_an_error_that_says_where_to_resume() -> None:
    stream = response_events(
        RUN_ID, "hypereyes", _played(_events()[:2], fail=True), _records([_info(None)])
    )
    *events, error = _responses(await _all(stream))
    assert error.type == "error" and error.sequence_number == events[-1].sequence_number
    assert f"starting_after={events[-1].sequence_number}" in error.message


def test_an_event_log_numbers_every_event_and_sends_those_past_where_it_resumes() -> None:
    log = EventLog(starting_after=1)
    sent = [log("response.created"), log("response.in_progress"), log("response.completed")]
    assert sent[:2] == [None, None] and sent[2] is not None and log.last == 2
    assert _data([sent[2]]) == [{"type": "response.completed", "sequence_number": 2}]
    assert _data([log.error("cut")])[0]["sequence_number"] == 2


@pytest.mark.parametrize(("result", "status"), [(None, "queued"), (_result(), "completed")])
def test_a_run_response_is_its_runs_status_and_answer(
    result: RunResult | None, status: str
) -> None:
    view = RunResponse(_info(result), "hypereyes")
    assert view.status() == status
    assert view.answer()[0] == (ANSWER if result else "")
