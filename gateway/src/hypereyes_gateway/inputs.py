"""What a request brings, checked before anything is queued: the question, the images.

Every refusal is an `InputError` naming the field and saying what to change. Images are
decoded here (format allow-list, pixel-bomb guard from the header, size) so that a run is
never queued with an image the worker would refuse; the bytes are passed on as received.
"""

import asyncio
import base64
import binascii
import re
from collections.abc import Sequence
from typing import NamedTuple

from hypereyes.images import (
    ImageError,
    check_jpeg,
    decode_image,
    peek_image,
    pixels,
    release_memory,
)
from hypereyes.protocol.actions import clean_text
from hypereyes.protocol.prompts import follow_up
from hypereyes_api.v1 import ImageInput
from hypereyes_gateway import metrics
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.fetch import FetchError, ImageFetcher
from hypereyes_gateway.settings import GatewaySettings

MAX_ASPECT_RATIO = 200
"""Qwen-VL's image processor refuses images longer than 200 times their width."""
_DATA_URL = re.compile(r"^data:(?P<mime>[\w.+-]+/[\w.+-]+)?(?:;[\w-]+=[\w.-]+)*;base64,", re.I)


class InputError(ApiError):
    def __init__(self, message: str, *, param: str | None = None, status: int = 422) -> None:
        super().__init__(status, message, param=param, reason="invalid")


class CheckedImage(NamedTuple):
    data: bytes
    """As received."""
    pixels: int
    """Decoded."""


DECODES_AT_ONCE = 2
RELEASE_AFTER_PIXELS = 4_000_000
"""Images this large leave enough freed memory behind to hand back at once."""


class Inputs:
    def __init__(self, settings: GatewaySettings, fetcher: ImageFetcher) -> None:
        self._settings = settings
        self._fetcher = fetcher
        # Decoding checks an image whole: a 40 M-pixel one takes 120 MB while it runs, so
        # however many clients send images at once, this process decodes two at a time.
        self._decoding = asyncio.Semaphore(DECODES_AT_ONCE)

    def question(self, text: str, *, param: str = "question") -> str:
        question = clean_text(text).strip()
        if not question:
            raise InputError("the question is empty", param=param)
        limit = self._settings.GATEWAY_MAX_QUESTION_CHARS
        if len(question) > limit:
            raise InputError(
                f"the question is {len(question):,} characters; the limit is {limit:,}",
                param=param,
            )
        return question

    def context(self, history: Sequence[tuple[str, str]], *, param: str) -> list[tuple[str, str]]:
        """Earlier exchanges as the policy will read them: the text cleaned as a question's
        is, and all of it within `GATEWAY_MAX_CONTEXT_CHARS`."""
        cleaned = [(clean_text(q).strip(), clean_text(a).strip()) for q, a in history]
        size = len(follow_up("", cleaned))
        limit = self._settings.GATEWAY_MAX_CONTEXT_CHARS
        if size > limit:
            raise InputError(
                f"the earlier exchanges are {size:,} characters; the limit is {limit:,} "
                "(send fewer or shorter earlier messages, or start a new conversation)",
                param=param,
            )
        return cleaned

    def count(self, n: int, *, param: str = "images") -> None:
        limit = self._settings.GATEWAY_MAX_IMAGES
        if n > limit:
            raise InputError(f"{n} images; the limit is {limit} per request", param=param)

    async def image(self, source: ImageInput, *, param: str, pixels_left: int) -> CheckedImage:
        if source.url is not None and not source.url.startswith("data:"):
            try:
                with metrics.FETCH.time():
                    data = await self._fetcher.fetch(source.url)
            except FetchError as exc:
                raise InputError(f"{param}: {exc}", param=param) from None
        else:
            data = self._base64(source.data or source.url or "", param)
        return await self.image_bytes(data, param=param, pixels_left=pixels_left)

    async def image_bytes(self, data: bytes, *, param: str, pixels_left: int) -> CheckedImage:
        """`data`, checked; `pixels_left`: what the request's images may still have
        together (decoded pixels, read from the header before anything is decoded)."""
        limit = self._settings.GATEWAY_MAX_IMAGE_BYTES
        if len(data) > limit:
            raise InputError(
                f"{param}: the image is {len(data):,} bytes; the limit is {limit:,}", param=param
            )
        count = pixels(data) or 0
        if count > pixels_left and count <= self._settings.GATEWAY_MAX_IMAGE_PIXELS:
            total = self._settings.GATEWAY_MAX_REQUEST_PIXELS
            raise InputError(
                f"{param}: with this image ({count:,} pixels) the run's images (a session's "
                f"and this request's) are over {total:,} pixels together; send fewer or "
                "smaller images, or start a new session",
                param=param,
            )
        try:
            async with self._decoding:
                width, height = await asyncio.to_thread(self._decoded_size, data)
        except ImageError as exc:
            raise InputError(f"{param}: {exc}", param=param) from None
        if max(width, height) > MAX_ASPECT_RATIO * min(width, height):
            raise InputError(
                f"{param}: the image is {width}×{height}; one side may be at most "
                f"{MAX_ASPECT_RATIO} times the other",
                param=param,
            )
        return CheckedImage(data, width * height)

    def _decoded_size(self, data: bytes) -> tuple[int, int]:
        """The image's size, once it is known to decode to the end: a JPEG (most of what
        clients send) at 1/8 scale, a third of a full decode's CPU; anything else whole."""
        header = peek_image(data, max_pixels=self._settings.GATEWAY_MAX_IMAGE_PIXELS)
        if header.format == "JPEG":
            check_jpeg(data)
            return header.width, header.height
        width, height = decode_image(
            data, max_pixels=self._settings.GATEWAY_MAX_IMAGE_PIXELS
        ).image.size
        if width * height >= RELEASE_AFTER_PIXELS:
            release_memory()  # its pixels are garbage already: give their memory back
        return width, height

    def _base64(self, text: str, param: str) -> bytes:
        match = _DATA_URL.match(text)
        if text.startswith("data:") and match is None:
            raise InputError(
                f"{param}: a data URL must be base64 (data:image/...;base64,...)", param=param
            )
        payload = text[match.end() :] if match else text
        limit = self._settings.GATEWAY_MAX_IMAGE_BYTES
        if len(payload) * 3 // 4 > limit + 3:
            raise InputError(
                f"{param}: the image is over the limit of {limit:,} bytes", param=param
            )
        try:
            return base64.b64decode("".join(payload.split()), validate=True)
        except (binascii.Error, ValueError):
            raise InputError(f"{param}: `data` is not valid base64", param=param) from None
