"""Every event the engine emits is one of the event models, reads back as itself, and says
what a client shows without re-parsing the model's text (the worker's own events, and
the stream as stored in Redis, are checked in `test_worker.py`)."""

import json
from typing import get_args

from demo.mosaics import HERE, MOSAICS
from hypereyes_api import events
from hypereyes_orchestrator.engine import RunHooks
from tests.integration.conftest import EngineFactory, SimFactory

QUESTION = "What is in the picture?"
MODELS = get_args(get_args(events.Event)[0])


class Recorder(RunHooks):
    def __init__(self) -> None:
        self.events: list[events.Event] = []

    async def event(self, event: events.Event) -> None:
        self.events.append(event)


def _call(name: str, **arguments: object) -> str:
    return f"<tool_call>{json.dumps({'name': name, 'arguments': arguments})}</tool_call>"


def _read_back(seen: list[events.Event]) -> None:
    for event in seen:
        assert type(event) in MODELS
        assert events.EVENT.validate_json(event.model_dump_json()) == event


async def test_a_mosaic_runs_events_carry_boxes_new_ids_and_results(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    mosaic = MOSAICS[0]
    recorder = Recorder()
    image = (HERE / mosaic.file).read_bytes()
    result = await engine_for(await sim_app()).run(mosaic.question, [image], hooks=recorder)
    seen = recorder.events
    _read_back(seen)
    assert result.status == "completed"
    planned = [e for e in seen if isinstance(e, events.ToolStarted)]
    finished = [e for e in seen if isinstance(e, events.ToolFinished)]
    outputs = [e for e in seen if isinstance(e, events.ModelOutput)]
    regions = planned[0].regions
    assert planned[0].name == "image_search" and planned[0].image_id == "img_0"
    assert regions is not None and [r.image_id for r in regions] == ["img_1", "img_2"]
    assert all(r.box is not None and all(0 <= v <= 1 for v in r.box) for r in regions)
    assert all(r.attached and r.error is None for r in regions)
    assert outputs[0].tool_calls[0].arguments["area"] == [r.box for r in regions]
    assert planned[1].queries is not None and len(planned[1].queries) == 2
    looked = finished[0].searches
    assert [s.target for s in looked] == ["img_1", "img_2"]
    assert all(s.results and s.results[0].title and s.error is None for s in looked)
    assert [s.target for s in finished[1].searches] == planned[1].queries
    assert finished[0].content == result.trajectory[0].tools[0].content
    answer = seen[-1]
    assert isinstance(answer, events.Answer) and answer.answer == result.answer
    assert [e.turn for e in seen if isinstance(e, events.TurnStarted)] == [0, 1, 2]


async def test_every_kind_of_call_and_turn_is_told_as_typed_fields(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    turns = [
        "<reason>look</reason>"
        + _call(
            "image_search", image_id="img_0", area=[[0, 0, 0.5, 1], [2, "x"], [0.5, 0, 1.5, 1]]
        ),
        "<reason>zoom</reason>" + _call("zoom", image_id="img_0"),
        "<reason>again</reason>" + _call("image_search", image_id="img_9"),
        "no tags at all",
        "<reason>read</reason>" + _call("text_search", input=["Hubble", "Grace Hopper"]),
        "<reason>done</reason><answer>a picture</answer>",
    ]
    image = (HERE / MOSAICS[0].file).read_bytes()
    recorder = Recorder()
    policy = await sim_app(turns, QUESTION)
    result = await engine_for(policy).run(QUESTION, [image], hooks=recorder)
    seen = recorder.events
    _read_back(seen)
    assert result.status == "completed" and result.answer == "a picture"
    crop, unknown, invalid, text = (e for e in seen if isinstance(e, events.ToolStarted))
    assert crop.regions is not None
    ok, unreadable, clamped = crop.regions
    assert (ok.image_id, ok.box, ok.attached, ok.error) == ("img_1", [0, 0, 0.5, 1], True, None)
    assert unreadable.image_id == "img_2" and unreadable.box is None and unreadable.error
    assert clamped.image_id == "img_3" and clamped.box == [0.5, 0, 1, 1]
    assert unknown.name == "zoom" and unknown.error and unknown.regions is None
    assert invalid.image_id is None and invalid.error and "img_9" in invalid.error
    assert text.queries == ["Hubble", "Grace Hopper"] and text.call == 0 and text.turn == 4
    malformed = [e for e in seen if isinstance(e, events.ModelOutput) and e.kind == "malformed"]
    assert len(malformed) == 1 and malformed[0].problems and malformed[0].turn == 3
    first = next(e for e in seen if isinstance(e, events.ToolFinished))
    assert [s.target for s in first.searches] == ["img_1", "img_3"]  # the failed box: no search
    assert all(s.results for s in first.searches)


async def test_a_failed_run_says_why_in_an_error_event(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    recorder = Recorder()
    policy = await sim_app(["no tags", "still no tags"], QUESTION)
    result = await engine_for(policy).run(QUESTION, [], hooks=recorder)
    _read_back(recorder.events)
    assert result.status == "failed"
    error = recorder.events[-1]
    assert isinstance(error, events.RunError) and error.status == "failed"
    assert error.message == result.error
