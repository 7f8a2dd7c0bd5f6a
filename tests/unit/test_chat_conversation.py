"""A chat's messages as a run's question: images stay with the words they came with."""

from typing import Any

from hypereyes_gateway.openai.chat.protocol import RequestMessage
from hypereyes_gateway.openai.conversation import conversation

PNG = "data:image/png;base64,iVBORw0KGgo="


def user(text: str, images: int = 0) -> RequestMessage:
    parts: list[dict[str, Any]] = [{"type": "text", "text": text}]
    parts += [{"type": "image_url", "image_url": {"url": PNG}}] * images
    return RequestMessage.model_validate({"role": "user", "content": parts})


def assistant(text: str) -> RequestMessage:
    return RequestMessage.model_validate({"role": "assistant", "content": text})


def test_one_question_with_its_images_is_asked_as_trained() -> None:
    chat = conversation([user("Who are they?", images=2)])
    assert chat.question == "Who are they?" and len(chat.images) == 2 and chat.history == []


def test_images_from_several_messages_are_named_with_their_words() -> None:
    chat = conversation(
        [
            user("Who is this?", images=1),
            assistant("Grace Hopper."),
            user("And these two?", images=2),
        ]
    )
    assert chat.history == [("Who is this? (image img_0)", "Grace Hopper.")]
    assert chat.question == "And these two? (images img_1, img_2)"
    assert len(chat.images) == 3


def test_an_earlier_image_is_named_where_it_came() -> None:
    chat = conversation([user("What is this?", images=1), assistant("A rocket."), user("When?")])
    assert chat.history == [("What is this? (image img_0)", "A rocket.")]
    assert chat.question == "When?"
