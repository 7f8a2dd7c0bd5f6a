"""The conversation as the policy receives it: each image's bytes once, then its uuid."""

import json
from typing import Any

from hypereyes_orchestrator.transcript import Transcript


def image(n: int) -> dict[str, Any]:
    return {
        "type": "image_url",
        "image_url": {"url": f"data:image/png;base64,{n}"},
        "uuid": f"u{n}",
    }


def by_uuid(n: int) -> dict[str, Any]:
    return {"type": "image_url", "image_url": None, "uuid": f"u{n}"}


def user(text: str, *images: int) -> dict[str, Any]:
    return {
        "role": "user",
        "content": [*(image(n) for n in images), {"type": "text", "text": text}],
    }


def conversation() -> list[dict[str, Any]]:
    return [{"role": "system", "content": "S"}, user("Q?", 0)]


def sent(transcript: Transcript) -> tuple[list[dict[str, Any]], int, int]:
    body = transcript.body()
    transcript.taken(body)
    return json.loads(b"".join(body.pieces())), body.data_images, body.uuid_images


def test_the_first_turn_sends_the_conversation_as_it_is() -> None:
    messages = conversation()
    assert sent(Transcript(messages)) == (messages, 1, 0)


def test_later_turns_name_the_images_the_policy_has_by_uuid_and_send_new_ones() -> None:
    messages = conversation()
    transcript = Transcript(messages)
    sent(transcript)
    messages += [{"role": "assistant", "content": "look"}, user("crops", 1, 2)]
    body, data, uuids = sent(transcript)
    assert (data, uuids) == (2, 1)
    assert body[1]["content"] == [by_uuid(0), {"type": "text", "text": "Q?"}]
    assert body[2:] == messages[2:]  # the new messages as they are, bytes and all
    messages.append({"role": "assistant", "content": "answer"})
    body, data, uuids = sent(transcript)
    assert (data, uuids) == (0, 3)
    assert body[3]["content"][:2] == [by_uuid(1), by_uuid(2)]
    assert body[0] == messages[0] and body[2] == messages[2] and body[4] == messages[4]


def test_forgotten_images_are_sent_again_once() -> None:
    messages = conversation()
    transcript = Transcript(messages)
    sent(transcript)
    messages.append(user("crops", 1))
    transcript.forget()
    assert transcript.needs_encoding()
    assert sent(transcript) == (messages, 2, 0)
    assert not transcript.needs_encoding()
    assert sent(transcript)[1:] == (0, 2)


def test_without_uuids_every_turn_sends_every_image() -> None:
    messages = conversation()
    transcript = Transcript(messages, by_uuid=False)
    sent(transcript)
    messages.append(user("crops", 1))
    assert sent(transcript) == (messages, 2, 0)
    assert not transcript.needs_encoding()  # the kept messages are encoded once
    assert sent(transcript) == (messages, 2, 0)
