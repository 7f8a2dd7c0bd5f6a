"""The conversation as the policy receives it: each message's JSON encoded once per run, and
each image's bytes sent once, the turns after by its `uuid` alone.

vLLM keeps what it has processed of an image in its multimodal cache under the part's
`uuid` (the orchestrator sends the sha256 of the image's bytes) and resolves a part with
no data, `{"type": "image_url", "image_url": null, "uuid": …}`, from it. So the messages
of the turns vLLM has taken go by uuid, only the new ones with their images' bytes. An
image vLLM no longer holds (evicted, vLLM restarted, another replica took the turn) makes
it refuse the turn with a 400; `forget` then has the next body carry every image again.
"""

from dataclasses import dataclass
from typing import Any

from pydantic_core import to_json

Message = dict[str, Any]


@dataclass(frozen=True)
class Body:
    """The `messages` array of one request, encoded."""

    fragments: list[bytes]
    """Each message's JSON, in order: as many as the conversation held (it only grows)."""
    data_images: int
    """Images sent with their bytes."""
    uuid_images: int
    """Images named by uuid alone."""

    def pieces(self) -> list[bytes]:
        """The array in pieces, to be joined once with the rest of the request."""
        pieces = [b"["]
        for fragment in self.fragments:
            pieces += (fragment, b",")
        pieces[-1] = b"]" if self.fragments else b"[]"
        return pieces


class Transcript:
    def __init__(self, messages: list[Message], *, by_uuid: bool = True) -> None:
        self.messages = messages
        """The run's conversation, shared with the engine, which only appends to it."""
        self._by_uuid = by_uuid
        self._kept: list[bytes] = []
        """For each message the policy has taken: what is sent for it from then on."""
        self._resend = False

    def body(self) -> Body:
        """The messages to send: those the policy has taken as kept, the rest in full.
        A body with new images encodes their bytes: call it in a thread then."""
        fragments: list[bytes] = []
        data = by_uuid = 0
        for index, message in enumerate(self.messages):
            images = len(_images(message))
            if index >= self._first_unkept():
                fragments.append(to_json(message))
                data += images
                continue
            fragments.append(self._kept[index])
            if self._by_uuid:
                by_uuid += images
            else:
                data += images
        return Body(fragments, data, by_uuid)

    def needs_encoding(self) -> bool:
        """Whether the next body encodes an image's bytes (worth a thread)."""
        return any(_images(message) for message in self.messages[self._first_unkept() :])

    def _first_unkept(self) -> int:
        """The first message the next body sends in full."""
        return 0 if self._resend else len(self._kept)

    def taken(self, body: Body) -> None:
        """The policy took `body`: it holds every image in it."""
        self._resend = False
        for message, fragment in zip(
            self.messages[len(self._kept) : len(body.fragments)],
            body.fragments[len(self._kept) :],
            strict=True,
        ):
            keep = self._by_uuid and _images(message)
            self._kept.append(to_json(_by_uuid(message)) if keep else fragment)

    def forget(self) -> None:
        """The policy holds none of the images any more: the next body sends them all."""
        self._resend = True


def _images(message: Message) -> list[dict[str, Any]]:
    content = message.get("content")
    if not isinstance(content, list):
        return []
    return [part for part in content if part.get("type") == "image_url"]


def _by_uuid(message: Message) -> Message:
    content = [
        {"type": "image_url", "image_url": None, "uuid": part["uuid"]}
        if part.get("type") == "image_url" and part.get("uuid")
        else part
        for part in message["content"]
    ]
    return {**message, "content": content}
