"""The messages sent to the policy, derived from a run's state: one way, live or resumed.

The conversation is the system prompt, the user's images and question, then per turn the
policy's text and (unless the turn ended the run) the message that answered it.
"""

import base64
from collections.abc import Sequence
from typing import Any

from PIL import Image

from hypereyes.images import (
    DecodedImage,
    content_hash,
    crop_source,
    decode_image,
    encode_png,
    fit_token_budget,
)
from hypereyes.protocol.prompts import system_prompt
from hypereyes_api.runs import TurnRecord
from hypereyes_orchestrator.state import RunState

Parts = dict[str, dict[str, Any]]
"""Image id → its `image_url` content part."""


def image_part(image: Image.Image) -> dict[str, Any]:
    """The image within the visual-token budget, as a PNG data URL with a stable `uuid`
    (its sha256), vLLM's key for it in its multimodal cache. CPU-heavy: call it in a
    thread."""
    return _part(encode_png(fit_token_budget(image)), "image/png")


def input_part(data: bytes, decoded: DecodedImage) -> dict[str, Any]:
    """A user's image: passed on as received when the model would see the same pixels
    (within the budget, plain JPEG or PNG), else re-encoded like a crop."""
    if decoded.plain and fit_token_budget(decoded.image).size == decoded.image.size:
        return _part(data, "image/jpeg" if decoded.format == "JPEG" else "image/png")
    return image_part(decoded.image)


def _part(data: bytes, mime: str) -> dict[str, Any]:
    url = f"data:{mime};base64," + base64.b64encode(data).decode()
    return {"type": "image_url", "image_url": {"url": url}, "uuid": content_hash(data)}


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


def restore(state: RunState, images: Sequence[bytes]) -> Parts:
    """Decode the inputs, recut the crops and encode every attached image: at a run's
    start, or byte-identical to then on resume. Raises ImageError for an input that
    can't be used. CPU-heavy: call it in a thread."""
    parts: Parts = {}
    sources: list[Image.Image] = []
    for image_id, data in zip(input_ids(state), images, strict=True):
        # One at a time: of each, only its budget-sized part and its crop source are kept.
        decoded = decode_image(data)
        parts[image_id] = input_part(data, decoded)
        sources.append(crop_source(decoded.image))
    state.registry.restore(sources)
    for image_id in (i for turn in state.trajectory for i in turn.attached):
        image = state.registry.get(image_id)
        if image is not None:
            parts[image_id] = image_part(image)
    return parts


def _text(text: str) -> dict[str, Any]:
    return {"type": "text", "text": text}
