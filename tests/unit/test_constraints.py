"""The constrained-decoding grammar admits only turns the parser acts on."""

import json
import re

from hypothesis import given, settings
from hypothesis import strategies as st

from hypereyes.protocol.actions import parse_turn
from hypereyes.protocol.constraints import actions, answer_only

ACTIONS, ANSWER_ONLY = actions(200), answer_only(200)


@settings(max_examples=300, deadline=None)
@given(st.from_regex(ACTIONS, fullmatch=True))
def test_every_constrained_turn_is_an_action(text: str) -> None:
    turn = parse_turn(text)
    assert turn.kind in ("answer", "tool_calls"), (text, turn.problems)
    for call in turn.tool_calls:
        assert call.name in ("image_search", "text_search")
        for box in call.arguments.get("area", []):
            assert len(box) == 4 and all(0 <= v <= 1 for v in box)


@settings(max_examples=100, deadline=None)
@given(st.from_regex(ANSWER_ONLY, fullmatch=True))
def test_the_last_turns_grammar_admits_only_an_answer(text: str) -> None:
    assert parse_turn(text).kind == "answer"


def test_the_grammar_refuses_what_the_protocol_refuses() -> None:
    call = {"name": "image_search", "arguments": {"image_id": "img_0", "area": [[0, 0, 1.5, 1]]}}
    for text in [
        f"<reason>r</reason><tool_call>{json.dumps(call)}</tool_call>",  # a number over 1
        '<reason>r</reason><tool_call>{"name": "web_search", "arguments": {}}</tool_call>',
        "<answer>no reasoning first</answer>",
        "<reason>r</reason>",  # no action
    ]:
        assert re.fullmatch(ACTIONS, text) is None, text
