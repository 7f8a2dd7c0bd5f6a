"""Token counts without a tokenizer: a documented approximation, not the model's.

Text: one token per 4 characters (rounded up) plus 4 per message for the chat template.
Images: Qwen3-VL's count, one token per 32×32 px cell (`hypereyes.images.visual_tokens`).
"""

import base64
import binascii
import io
import math
from collections.abc import Sequence

from PIL import Image

from hypereyes.images import (
    ALLOWED_FORMATS,
    DEFAULT_MAX_PIXELS,
    ImageError,
    decode_image,
    visual_tokens,
)
from hypereyes.openai_chat import ChatMessage

CHARS_PER_TOKEN = 4
TOKENS_PER_MESSAGE = 4


def text_tokens(text: str) -> int:
    return math.ceil(len(text) / CHARS_PER_TOKEN)


def image_tokens(width: int, height: int) -> int:
    return visual_tokens(width, height)


def _data_url_bytes(url: str) -> bytes:
    """The bytes of an inline image (`data:image/...;base64,...`): the simulator fetches
    nothing."""
    header, _, payload = url.partition(",")
    if not (header.startswith("data:image/") and header.endswith(";base64")):
        raise ImageError("the simulator takes images as base64 data URLs only")
    try:
        return base64.b64decode(payload, validate=True)
    except (binascii.Error, ValueError):
        raise ImageError("an image data URL is not valid base64") from None


def decode_data_url(url: str) -> Image.Image:
    return decode_image(_data_url_bytes(url)).image


def image_size(url: str) -> tuple[int, int]:
    """From the header only: counting tokens decodes no pixels."""
    try:
        with Image.open(io.BytesIO(_data_url_bytes(url)), formats=ALLOWED_FORMATS) as image:
            width, height = image.size
    except Image.DecompressionBombError:
        raise ImageError(
            f"an image has too many pixels; the limit is {DEFAULT_MAX_PIXELS:,}"
        ) from None
    except OSError:
        raise ImageError("an image data URL does not hold an image in an allowed format") from None
    if width * height > DEFAULT_MAX_PIXELS:
        raise ImageError(
            f"an image is {width}×{height} pixels; the limit is {DEFAULT_MAX_PIXELS:,}"
        )
    return width, height


def prompt_tokens(messages: Sequence[ChatMessage]) -> int:
    total = 0
    for message in messages:
        total += TOKENS_PER_MESSAGE + text_tokens(message.text())
        total += sum(image_tokens(*image_size(url)) for url in message.image_urls())
    return total
