"""The run events' models: one per `type`, read back exactly as written."""

from typing import get_args

import pytest
from pydantic import ValidationError

from hypereyes_api import events
from hypereyes_api.runs import Latency, RunResult, RunSummary, Usage
from hypereyes_search.api import SearchItem

SAMPLES: list[events.Event] = [
    events.RunStarted(attempt=2, worker="w-1", turn=1),
    events.TurnStarted(turn=0),
    events.ModelOutput(
        turn=0,
        text='<reason>r</reason><tool_call>{"name": "text_search"}</tool_call>',
        kind="tool_calls",
        reason="r",
        tool_calls=[events.ToolCall(name="text_search", arguments={"input": ["a"]})],
        finish_reason="stop",
        prompt_tokens=10,
        completion_tokens=5,
        cached_prompt_tokens=8,
    ),
    events.ToolStarted(
        turn=0,
        call=0,
        name="image_search",
        arguments={"image_id": "img_0", "area": [[0, 0, 1, 1], [2]]},
        image_id="img_0",
        regions=[
            events.Region(image_id="img_1", box=[0, 0, 1, 1], attached=True),
            events.Region(image_id="img_2", box=None, error="a box is four numbers"),
        ],
    ),
    events.ToolFinished(
        turn=0,
        call=0,
        name="image_search",
        searches=[
            events.SearchOutcome(
                target="img_1",
                results=[SearchItem(title="t", content="c", url="https://e.org", score=0.5)],
                cached=True,
            ),
        ],
        content="…",
        ms=12.5,
    ),
    events.Answer(turn=1, answer="Grace Hopper"),
    events.RunError(status="timeout", message="the run took over 1 s"),
    events.RunFinished(
        status="completed",
        answer="Grace Hopper",
        usage=Usage(prompt_tokens=10, completion_tokens=5),
        tool_rounds=1,
        tool_invocations=2,
        images=3,
        latency_ms=Latency(total_ms=1, policy_ms=1, tools_ms=0, overhead_ms=0),
    ),
]


def _kind(model: type[events.Event]) -> str:
    (kind,) = get_args(model.model_fields["type"].annotation)
    return str(kind)


def test_event_type_names_every_model_once_in_order() -> None:
    members = get_args(get_args(events.Event)[0])
    assert tuple(_kind(m) for m in members) == get_args(events.EventType)
    assert sorted(type(e).__name__ for e in SAMPLES) == sorted(m.__name__ for m in members)
    assert list(events.EVENT_MODELS.items()) == [(_kind(m), m) for m in members]


@pytest.mark.parametrize("event", SAMPLES, ids=lambda e: e.type)
def test_an_event_reads_back_as_the_same_model(event: events.Event) -> None:
    read = events.EVENT.validate_json(event.model_dump_json())
    assert type(read) is type(event) and read == event
    envelope = events.RunEvent.model_validate({"id": "1-0", "data": event.model_dump()})
    assert envelope.type == event.type and envelope.data == event


def test_an_unknown_type_or_a_missing_field_is_refused() -> None:
    with pytest.raises(ValidationError, match="does not match any of the expected tags"):
        events.EVENT.validate_python({"type": "turn.ended", "turn": 1})
    with pytest.raises(ValidationError, match="turn"):
        events.EVENT.validate_python({"type": "turn.started"})


def test_run_finished_carries_every_field_of_the_summary_and_no_trajectory() -> None:
    assert set(events.RunFinished.model_fields) == set(RunSummary.model_fields) | {"type"}
    result = RunResult.empty("cancelled", "cancelled before a worker started it", queue_s=0.5)
    finished = events.RunFinished.model_validate(result, from_attributes=True)
    assert finished.status == "cancelled" and finished.latency_ms.queue_ms == 500
    assert "trajectory" not in finished.model_dump()
