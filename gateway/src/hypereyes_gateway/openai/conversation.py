"""A chat's messages as a run's question: the last user message is the question (its text
parts) with the images of every user message (`image_url` parts: data URLs, or http(s)
URLs the gateway fetches); earlier user and assistant messages become its context
(`hypereyes.protocol.prompts.follow_up`), each user message naming the images it brought
when they came in more than the last one (`with_images`). System and developer messages
are not passed on: the policy's system prompt is the one it was trained with."""

from collections.abc import Sequence
from dataclasses import dataclass

from hypereyes.protocol.prompts import with_images
from hypereyes_api.runs import RunOptions
from hypereyes_api.v1 import ImageInput
from hypereyes_gateway.chain import Earlier
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.gateway import Ask, Surface
from hypereyes_gateway.openai.chat.protocol import RequestMessage

MAX_URL_CHARS = 2048


@dataclass(frozen=True)
class Conversation:
    question: str
    images: list[ImageInput]
    history: list[tuple[str, str]]
    """The earlier exchanges: (what the user asked, what the assistant answered)."""

    def ask(
        self,
        options: RunOptions,
        surface: Surface,
        *,
        tags: dict[str, str] | None = None,
        earlier: Earlier | None = None,
    ) -> Ask:
        """The conversation asked by `surface`'s API (`Ask` says what the rest are)."""
        return Ask(
            question=self.question,
            images=self.images,
            options=options,
            history=self.history,
            surface=surface,
            tags=tags or {},
            earlier=earlier,
        )


def conversation(messages: Sequence[RequestMessage], *, param: str = "messages") -> Conversation:
    """`param`: what the request calls the messages, for its errors."""
    turns = [m for m in messages if m.role in ("user", "assistant")]
    if not turns or turns[-1].role != "user":
        raise ApiError(400, "the last message must be the user's question", param=param)
    images = [_image(url, param) for m in turns if m.role == "user" for url in m.image_urls()]
    # All images in the last message: the question as trained. Else each message names the
    # images it brought, so "and this one?" stays with its picture.
    named = len(turns[-1].image_urls()) < len(images)
    history: list[tuple[str, str]] = []
    asked: list[str] = []
    seen = 0
    for message in turns:
        if message.role == "user":
            count = len(message.image_urls())
            text = message.text("\n")
            asked.append(with_images(text, seen, count) if named else text)
            seen += count
        elif asked:
            history.append(("\n".join(asked), message.text("\n")))
            asked = []
    return Conversation("\n".join(asked), images, history)


def _image(url: str, param: str) -> ImageInput:
    if url.startswith("data:"):
        return ImageInput(data=url)
    if len(url) > MAX_URL_CHARS:
        raise ApiError(400, f"an image URL is over {MAX_URL_CHARS} characters", param=param)
    return ImageInput(url=url)
