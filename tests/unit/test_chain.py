"""A response's chain, read from the run it continues: what the run recorded of its own
context, then its own exchange, and its images."""

import json

from hypereyes_api.runs import RunInfo, RunRequest, RunResult
from hypereyes_gateway.chain import Earlier, recorded
from hypereyes_gateway.sessions import MAX_HISTORY

SHAS = ["a" * 64, "b" * 64]


def ended(metadata: dict[str, str], answer: str | None = "It is Ada.") -> RunInfo:
    result = RunResult.empty("completed" if answer else "failed", "")
    return RunInfo(
        id="run_1",
        status=result.status,
        request=RunRequest(question="asked with context", images=SHAS, metadata=metadata),
        attempts=1,
        turns=1,
        created_at=0.0,
        result=result.model_copy(update={"answer": answer}),
    )


def test_a_run_is_continued_after_its_context_its_exchange_and_its_images() -> None:
    history = [("Who is this? (image img_0)", "Grace.")]
    tags = recorded(history, "And this one? (image img_1)", "And this one?")
    earlier = Earlier.after(ended({"question": "And this one?", **tags}))
    assert earlier.exchanges == (*history, ("And this one? (image img_1)", "It is Ada."))
    assert earlier.images == tuple(SHAS)


def test_a_run_without_an_answer_adds_no_exchange_and_keeps_its_images() -> None:
    tags = recorded([("Who?", "Grace.")], "Who else?", "Who else?")
    assert "asked" not in tags  # the question as asked is the metadata's own
    earlier = Earlier.after(ended({"question": "Who else?", **tags}, answer=None))
    assert earlier.exchanges == (("Who?", "Grace."),) and earlier.images == tuple(SHAS)


def test_a_first_run_adds_its_question_and_a_long_chain_keeps_its_newest() -> None:
    assert recorded([], "Who?", "Who?") == {}
    assert Earlier.after(ended({"question": "Who?"})).exchanges == (("Who?", "It is Ada."),)
    history = [(f"Q{n}", f"A{n}") for n in range(MAX_HISTORY)]
    earlier = Earlier.after(ended({"question": "Last?", **recorded(history, "Last?", "Last?")}))
    assert earlier.exchanges == (*history[1:], ("Last?", "It is Ada."))


def test_a_context_not_recorded_as_expected_is_read_as_none() -> None:
    for raw in ("{not json", json.dumps({"q": "a"}), json.dumps([["q"], [1, 2], "x"])):
        earlier = Earlier.after(ended({"question": "Who?", "context": raw}))
        assert earlier.exchanges == (("Who?", "It is Ada."),)
