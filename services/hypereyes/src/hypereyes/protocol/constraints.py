"""The HyperEyes action grammar as a regular expression, for constrained decoding.

vLLM's `structured_outputs: {"regex": …}` makes generation follow it: a `<reason>` block,
then exactly one action — a `<tool_call>` of `image_search` (an image id, optionally up to
`MAX_BOXES` boxes of four numbers in [0, 1]) or `text_search` (up to `MAX_QUERIES`
queries), or an `<answer>`. With the real checkpoint it removes format failures; with
random weights it lets a test drive a real run. `ANSWER_ONLY` is the last turn's grammar:
when no tool calls are left, the only admitted action is the answer. `max_chars` bounds
the reasoning and the answer (a runaway generation ends instead of filling the context).
"""

MAX_BOXES = 8
MAX_QUERIES = 4
_NUMBER = r"(0(\.[0-9]{1,3})?|1(\.0{1,3})?)"
_BOX = rf"\[{_NUMBER}, {_NUMBER}, {_NUMBER}, {_NUMBER}\]"
_QUERY = r'"[A-Za-z0-9 ,.\'-]{1,60}"'
_IMAGE_SEARCH = (
    r'\{"name": "image_search", "arguments": \{"image_id": "img_[0-9]{1,2}"'
    rf'(, "area": \[{_BOX}(, {_BOX}){{0,{MAX_BOXES - 1}}}\])?\}}\}}'
)
_QUERIES = rf"\[{_QUERY}(, {_QUERY}){{0,{MAX_QUERIES - 1}}}\]"
_TEXT_SEARCH = rf'\{{"name": "text_search", "arguments": \{{"input": {_QUERIES}\}}\}}'


def actions(max_chars: int = 2000) -> str:
    """One turn: reasoning, then one tool call or the answer."""
    text = rf"[^<>]{{1,{max_chars}}}"
    call = rf"<tool_call>({_IMAGE_SEARCH}|{_TEXT_SEARCH})</tool_call>"
    return rf"<reason>{text}</reason>({call}|<answer>{text}</answer>)"


def answer_only(max_chars: int = 2000) -> str:
    """The last turn: reasoning, then the answer."""
    text = rf"[^<>]{{1,{max_chars}}}"
    return rf"<reason>{text}</reason><answer>{text}</answer>"
