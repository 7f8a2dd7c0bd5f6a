"""The messages sent to the policy, derived from a run's state: one way, live or resumed.

The conversation is the system prompt, the user's images and question, then per turn the
policy's text and (unless the turn ended the run) the message that answered it.
"""

import base64
from typing import Any

from PIL import Image

from hypereyes.images import content_hash, encode_png, fit_token_budget
from hypereyes.protocol.prompts import system_prompt
from hypereyes_orchestrator.api import TurnRecord
from hypereyes_orchestrator.state import RunState

Parts = dict[str, dict[str, Any]]
"""Image id → its `image_url` content part."""


def image_part(image: Image.Image) -> dict[str, Any]:
    """The image within the visual-token budget, as a data URL with a stable `uuid` (its
    sha256) so vLLM's multimodal cache can reuse it. CPU-heavy: call it in a thread."""
    png = encode_png(fit_token_budget(image))
    url = "data:image/png;base64," + base64.b64encode(png).decode()
    return {"type": "image_url", "image_url": {"url": url}, "uuid": content_hash(png)}


def input_ids(state: RunState) -> list[str]:
    return [f"img_{n}" for n in range(len(state.images))]


def opening(state: RunState, parts: Parts) -> list[dict[str, Any]]:
    content = [parts[image_id] for image_id in input_ids(state)]
    return [
        {"role": "system", "content": system_prompt(state.options.system_prompt)},
        {"role": "user", "content": [*content, {"type": "text", "text": state.question}]},
    ]


def after_turn(turn: TurnRecord, parts: Parts) -> list[dict[str, Any]]:
    messages: list[dict[str, Any]] = [{"role": "assistant", "content": turn.raw}]
    if turn.observation is None:
        return messages
    if turn.kind == "malformed":  # the repair message is plain text
        return [*messages, {"role": "user", "content": turn.observation}]
    content = [parts[image_id] for image_id in turn.attached]
    return [*messages, {"role": "user", "content": [*content, _text(turn.observation)]}]


def conversation(state: RunState, parts: Parts) -> list[dict[str, Any]]:
    messages = opening(state, parts)
    for turn in state.trajectory:
        messages.extend(after_turn(turn, parts))
    return messages


def restore(state: RunState, inputs: list[Image.Image]) -> Parts:
    """Bring a state's pixels back: recut its crops, re-encode every attached image
    (byte-identical to the first time). CPU-heavy: call it in a thread."""
    state.registry.restore(inputs)
    ids = input_ids(state) + [i for turn in state.trajectory for i in turn.attached]
    images = {i: state.registry.get(i) for i in ids}
    return {i: image_part(image) for i, image in images.items() if image is not None}


def _text(text: str) -> dict[str, Any]:
    return {"type": "text", "text": text}
