"""Malformed and hostile requests against the whole stack: every one is refused with the
right 4xx, a JSON error whose message says what to change (no stack trace), and nothing
is left behind: no run queued or created, no image, session or run slot stored.

One table, one row per request. Each row compares what Redis holds before and after its
request (runs and their events, sessions, images, run slots), so that a row marked as a
known bug (which may queue a run) can't fail the rows after it."""

import asyncio
import base64
import functools
import hashlib
import io
import json
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import httpx
import pytest
from PIL import Image
from redis.asyncio import Redis

from hypereyes_harness.stack import Stack, stack
from hypereyes_orchestrator.client import OrchestratorClient
from hypereyes_orchestrator.store import STREAM, run_key
from tests.waits import eventually

QUESTION = "Who is in the picture?"
BODY_LIMIT = 20_000_000
STORED = ("hx:run:*", "hx:session:*", "hx:img:*", "hx:limit:runs:*")
"""Runs (and their events), sessions, images and run slots: what a refusal must not leave."""


@pytest.fixture(scope="module")
def hx() -> Iterator[Stack]:
    # Rows that reach the gateway's checks count against the per-minute limit: lift it, so
    # that every row meets the check it is about rather than a 429.
    with stack(GATEWAY_RATE_LIMIT_RPM=60_000) as running:
        yield running


@pytest.fixture(scope="module")
def other_run(hx: Stack) -> str:
    """A finished run of the second key (a chat completion: it keeps no session)."""
    body = {"model": "hypereyes", "messages": [{"role": "user", "content": "What is Hubble?"}]}
    response = httpx.post(
        f"{hx.gateway}/v1/chat/completions", json=body, headers=hx.headers(1), timeout=60
    )
    assert response.status_code == 200, response.text
    run_id: str = response.json()["hypereyes"]["run_id"]
    return run_id


@pytest.fixture
async def http(hx: Stack) -> AsyncIterator[httpx.AsyncClient]:
    async with httpx.AsyncClient(base_url=hx.gateway, timeout=60) as client:
        yield client


@pytest.fixture
async def aredis(hx: Stack) -> AsyncIterator[Redis]:
    client = Redis.from_url(hx.redis_url)
    yield client
    await client.aclose()


# Images, made with Pillow


def encode(image: Image.Image, fmt: str) -> bytes:
    out = io.BytesIO()
    image.save(out, format=fmt)
    return out.getvalue()


@functools.cache
def jpeg() -> bytes:
    return encode(Image.new("RGB", (64, 48), (200, 120, 40)), "JPEG")


@functools.cache
def png() -> bytes:
    return encode(Image.new("RGB", (32, 32), (10, 200, 90)), "PNG")


@functools.cache
def big_png() -> bytes:
    """30 M pixels in a few kB: under the per-image limit, three are over the request's."""
    return encode(Image.new("1", (6000, 5000)), "PNG")


def truncated_jpeg() -> bytes:
    photo = encode(Image.effect_noise((256, 256), 64).convert("RGB"), "JPEG")
    return photo[: len(photo) // 2]


def polyglot() -> bytes:
    """A JPEG's first bytes (SOI, APP0 'JFIF'), then a script and a zip header."""
    return (
        b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + b"<?php system($_GET['c']); ?>" * 40 + b"PK\x03\x04"
    )


def tiff() -> bytes:
    return encode(Image.new("RGB", (16, 16)), "TIFF")


def bomb() -> bytes:
    """8000×6000 = 48 M pixels (over 40 M) in a PNG of a few kB."""
    return encode(Image.new("1", (8000, 6000)), "PNG")


def sliver() -> bytes:
    return encode(Image.new("L", (1, 100_000)), "PNG")


def oversized_jpeg() -> bytes:
    """A valid JPEG padded to 10.5 MB (decoders ignore what follows the image)."""
    return jpeg() + b"\0" * (10_500_000 - len(jpeg()))


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def data_url(data: bytes, mime: str = "image/jpeg") -> str:
    return f"data:{mime};base64,{b64(data)}"


async def stored(redis: Redis) -> set[str]:
    return {k.decode() for p in STORED async for k in redis.scan_iter(match=p)}


# The table

DEEP_JSON = b"[" * 4_000 + b"]" * 4_000
"""Past every parser's depth, within the objects and arrays a body may hold."""
WIDE_JSON = b"[" + b",".join([b"{}"] * 100_000) + b"]"
Json = Callable[[Stack], Any]
Files = Callable[[], list[tuple[str, tuple[str, bytes, str]]]]


@dataclass(frozen=True)
class Req:
    json: Json | None = None
    """The body, JSON-encoded; Content-Type application/json unless `content_type`."""
    path: str = "/v1/ask"
    """`{run}` is another key's run id, `{response}` its response's (in the body too)."""
    method: str = "POST"
    content: Callable[[], bytes] | None = None
    chunks: Callable[[], Iterator[bytes]] | None = None
    """A chunked body (no Content-Length)."""
    content_type: str | None = None
    files: Files | None = None
    form: dict[str, str] | None = None
    auth: int | str | None = 0
    """A key's index, a raw `Authorization` value, or None for no header."""
    headers: dict[str, str] = field(default_factory=dict)


def ask(*images: dict[str, str], question: str = QUESTION, **extra: Any) -> Req:
    body = {"question": question, **({"images": list(images)} if images else {}), **extra}
    return Req(json=lambda _: body)


def ask_image(make: Callable[[Stack], dict[str, str]]) -> Req:
    return Req(json=lambda s: {"question": QUESTION, "images": [make(s)]})


def ask_data(data: Callable[[], bytes], mime: str = "image/jpeg") -> Req:
    return ask_image(lambda _: {"data": data_url(data(), mime)})


def options(**values: Any) -> Req:
    return ask(options=values)


def form(files: Files | None = None, **fields: str) -> Req:
    """A multipart form; with a good image unless `files` (a refusal must not store it)."""
    return Req(files=files or upload("good.jpg", jpeg, "image/jpeg"), form=fields)


def authed(auth: str | None) -> Req:
    return replace(ask(), auth=auth)


def chat(*messages: dict[str, Any], model: str = "hypereyes", **extra: Any) -> Req:
    body = {"model": model, "messages": list(messages), **extra}
    return Req(json=lambda _: body, path="/v1/chat/completions")


def respond(*, model: str = "hypereyes", **fields: Any) -> Req:
    body = {"model": model, "input": "Who is this?", **fields}
    return Req(json=lambda _: body, path="/v1/responses")


def input_image(url: str) -> list[dict[str, Any]]:
    content = [{"type": "input_text", "text": "What is this?"}]
    return [{"role": "user", "content": [*content, {"type": "input_image", "image_url": url}]}]


def user(text: str = "Hi?", *images: str) -> dict[str, Any]:
    if not images:
        return {"role": "user", "content": text}
    parts: list[dict[str, Any]] = [{"type": "text", "text": text}]
    parts += [{"type": "image_url", "image_url": {"url": url}} for url in images]
    return {"role": "user", "content": parts}


def chat_image(make: Callable[[Stack], str]) -> Req:
    return Req(
        json=lambda s: {"model": "hypereyes", "messages": [user("What is this?", make(s))]},
        path="/v1/chat/completions",
    )


def over_body_limit() -> bytes:
    data = b"A" * (BODY_LIMIT + 1_000_000)
    return b'{"question": "x", "images": [{"data": "' + data + b'"}]}'


def chunked_over_body_limit() -> Iterator[bytes]:
    yield b'{"question": "x", "images": [{"data": "'
    for _ in range(21):
        yield b"A" * 1_000_000
    yield b'"}]}'


def loopback(s: Stack) -> str:
    return f"http://127.0.0.1:{s.images_port}/two_people.jpg"


def upload(name: str, data: Callable[[], bytes], mime: str, *, count: int = 1) -> Files:
    return lambda: [("image", (name, data(), mime))] * count


CASES = [
    # Authorization
    pytest.param(authed(None), 401, "Authorization: Bearer <key>", id="no-authorization"),
    pytest.param(authed("Bearer hx-wrong-key"), 401, "valid API key", id="wrong-key"),
    pytest.param(authed("Basic aHgtdGVzdC1rZXktb25lOg=="), 401, "Bearer <key>", id="basic-auth"),
    pytest.param(authed("Bearer"), 401, "Bearer <key>", id="bearer-without-key"),
    pytest.param(authed("hx-test-key-one"), 401, "Bearer <key>", id="key-without-scheme"),
    # The body
    pytest.param(Req(content=lambda: b""), 422, "not valid JSON", id="empty-body"),
    pytest.param(Req(content=lambda: b"{question: hi"), 422, "not valid JSON", id="not-json"),
    pytest.param(
        Req(content=lambda: b'{"question": "q", "images": ' + DEEP_JSON + b"}"),
        422,
        "recursion limit exceeded",
        id="nested-too-deeply",
    ),
    pytest.param(
        Req(content=lambda: b'{"question": "\xff\xfe"}'), 422, "not valid JSON", id="not-utf8"
    ),
    pytest.param(
        Req(json=lambda _: [{"question": QUESTION}]),
        422,
        "body: Input should be an object",
        id="json-array",
    ),
    pytest.param(
        Req(json=lambda _: {"question": QUESTION}, content_type="text/plain"),
        415,
        "Content-Type: application/json",
        id="text-plain",
    ),
    pytest.param(
        Req(content=lambda: b"<ask><question>hi</question></ask>", content_type="application/xml"),
        415,
        "Content-Type: application/json",
        id="xml",
    ),
    pytest.param(
        Req(content=lambda: b'{"question": "hi"}', content_type=""),
        415,
        "multipart/form-data",
        id="no-content-type",
    ),
    pytest.param(
        Req(chunks=chunked_over_body_limit), 413, "20,000,000 bytes", id="chunked-over-20mb"
    ),
    pytest.param(Req(content=over_body_limit), 413, "20,000,000 bytes", id="body-over-20mb"),
    # The question
    pytest.param(Req(json=lambda _: {}), 422, "question: Field required", id="no-question"),
    pytest.param(ask(question=""), 422, "the question is empty", id="empty-question"),
    pytest.param(
        replace(
            ask(question="", options={"stream": True}), headers={"Accept": "text/event-stream"}
        ),
        422,
        "the question is empty",
        id="empty-question-streamed",
    ),
    pytest.param(ask(question=" \n\t "), 422, "the question is empty", id="blank-question"),
    pytest.param(
        ask(question="x" * 4001), 422, "4,001 characters; the limit is 4,000", id="4001-chars"
    ),
    pytest.param(
        Req(json=lambda _: {"question": 42}),
        422,
        "question: Input should be a valid string",
        id="question-a-number",
    ),
    pytest.param(
        Req(json=lambda _: {"question": None}),
        422,
        "question: Input should be a valid str",
        id="question-null",
    ),
    pytest.param(ask(model="gpt-4o"), 422, "model: Extra inputs", id="unknown-field"),
    # Options
    pytest.param(options(beam=4), 422, "options.beam: Extra inputs", id="unknown-option"),
    pytest.param(options(max_turns=0), 422, "options.max_turns", id="max-turns-0"),
    pytest.param(
        options(max_turns=51),
        422,
        "max_turns: Input should be less than or equal to 50",
        id="max-turns-51",
    ),
    pytest.param(
        options(temperature=-1),
        422,
        "temperature: Input should be greater than or equal",
        id="temperature-minus-1",
    ),
    pytest.param(options(temperature=3), 422, "less than or equal to 2", id="temperature-3"),
    pytest.param(
        options(timeout_s=0),
        422,
        "timeout_s: Input should be greater than 0",
        id="timeout-0",
    ),
    pytest.param(options(max_tool_calls=50), 422, "options.max_tool_calls", id="max-tool-calls-50"),
    pytest.param(
        options(max_turns="many"),
        422,
        "max_turns: Input should be a valid integer",
        id="max-turns-a-string",
    ),
    pytest.param(options(stream="perhaps"), 422, "valid boolean", id="stream-not-a-bool"),
    pytest.param(
        ask(options="fast"),
        422,
        "options: Input should be an object",
        id="options-a-string",
    ),
    # Images
    pytest.param(ask(*[{"data": b64(png())}] * 9), 422, "9 images; the limit is 8", id="9-images"),
    pytest.param(
        Req(json=lambda _: {"question": QUESTION, "images": {"data": b64(png())}}),
        422,
        "images: Input should be a valid array",
        id="images-not-a-list",
    ),
    pytest.param(
        ask({"url": "http://localhost/x.jpg", "data": "AAAA"}),
        422,
        "exactly one of `url` and `data`",
        id="url-and-data",
    ),
    pytest.param(ask({}), 422, "exactly one of `url` and `data`", id="neither-url-nor-data"),
    pytest.param(ask({"data": "not base64!"}), 422, "not valid base64", id="bad-base64"),
    pytest.param(
        ask({"data": "data:image/png,hello"}),
        422,
        "a data URL must be base64",
        id="data-url-not-base64",
    ),
    pytest.param(ask({"data": ""}), 422, "the image is empty", id="empty-image"),
    pytest.param(ask_data(truncated_jpeg), 422, "truncated or corrupt", id="truncated-jpeg"),
    pytest.param(ask_data(polyglot), 422, "not an image in an allowed format", id="polyglot"),
    pytest.param(
        ask_data(tiff, "image/tiff"),
        422,
        "allowed format (JPEG, PNG, WEBP, GIF, BMP)",
        id="tiff",
    ),
    pytest.param(
        ask_data(bomb, "image/png"),
        422,
        "8000×6000 = 48,000,000 pixels; the limit is",
        id="pixel-bomb",
    ),
    pytest.param(
        ask_data(sliver, "image/png"),
        422,
        "1×100000; one side may be at most 200 times",
        id="aspect-ratio",
    ),
    pytest.param(
        ask_data(oversized_jpeg), 422, "over the limit of 10,000,000 bytes", id="10.5mb-image"
    ),
    # Image URLs
    pytest.param(
        ask_image(lambda s: {"url": loopback(s)}),
        422,
        "127.0.0.1: loopback",
        id="url-127.0.0.1",
    ),
    pytest.param(
        ask({"url": "http://169.254.169.254/latest/meta-data/"}),
        422,
        "not on the public internet (169.254.169.254: cloud metadata address)",
        id="url-metadata",
    ),
    pytest.param(ask({"url": "http://[::1]/x"}), 422, "::1: loopback", id="url-ipv6-loopback"),
    pytest.param(
        ask({"url": "http://[::ffff:10.0.0.1]/x.jpg"}),
        422,
        "private address",
        id="url-ipv4-mapped-private",
    ),
    pytest.param(
        ask({"url": "file:///etc/passwd"}), 422, "only http:// and https://", id="url-file"
    ),
    pytest.param(ask({"url": "ftp://localhost/x.jpg"}), 422, "not ftp:", id="url-ftp"),
    pytest.param(
        ask_image(lambda s: {"url": f"http://user:pw@localhost:{s.images_port}/two_people.jpg"}),
        422,
        "must not contain a username or password",
        id="url-credentials",
    ),
    pytest.param(
        ask_image(lambda s: {"url": f"{s.images}/to-loopback"}),
        422,
        "redirects to a host that is not on the public internet",
        id="url-redirect-to-loopback",
    ),
    pytest.param(
        ask({"url": "http://xn--/x.jpg"}),
        422,
        "host 'xn--' is not a valid domain name",
        id="url-malformed-punycode",
    ),
    pytest.param(
        ask_image(lambda s: {"url": f"{s.images}/to-bad-punycode"}),
        422,
        "redirects to an address that can't be used: its host is not a valid domain name",
        id="url-redirect-to-malformed-punycode",
    ),
    pytest.param(
        ask_image(lambda s: {"url": f"{s.images}/no-such.jpg"}),
        422,
        "returned HTTP 404",
        id="url-404",
    ),
    pytest.param(
        ask_image(lambda s: {"url": f"{s.images}/mosaics.py"}),
        422,
        "not an image in an allowed format",
        id="url-not-an-image",
    ),
    pytest.param(
        ask({"url": "http://localhost/" + "a" * 2100}),
        422,
        "at most 2048 characters",
        id="url-too-long",
    ),
    # Sessions and runs
    pytest.param(
        ask(session_id="sess_000000000000000000000000"),
        404,
        "no session 'sess_000000000000000000000000'",
        id="unknown-session",
    ),
    pytest.param(
        Req(method="GET", path="/v1/runs/{run}"), 404, "another key's", id="another-keys-run"
    ),
    pytest.param(
        Req(method="GET", path="/v1/runs/{run}/events"),
        404,
        "another key's",
        id="another-keys-events",
    ),
    pytest.param(
        Req(method="POST", path="/v1/runs/{run}/cancel"),
        404,
        "another key's",
        id="another-keys-cancel",
    ),
    pytest.param(
        ask(session_id="../../hx:run:*"), 404, "no session '../../hx:run:*'", id="hostile-session"
    ),
    pytest.param(
        Req(method="GET", path="/v1/runs/{run}?trajectory=maybe", auth=1),
        422,
        "trajectory: Input should be a valid boolean",
        id="trajectory-not-a-bool",
    ),
    pytest.param(
        Req(method="GET", path="/v1/runs/run_nope"),
        404,
        "no run 'run_nope'",
        id="unknown-run",
    ),
    pytest.param(
        Req(
            method="GET",
            path="/v1/runs/{run}/events",
            headers={"Last-Event-ID": "yesterday"},
            auth=1,
        ),
        422,
        "last-event-id",
        id="bad-last-event-id",
    ),
    pytest.param(
        Req(method="GET", path="/v1/runs/{run}/events?after=0-0;DROP", auth=1),
        422,
        "after",
        id="bad-after",
    ),
    # Ids past Redis's 64-bit parts: refused here, not a 200 that then breaks off.
    pytest.param(
        Req(
            method="GET",
            path="/v1/runs/{run}/events",
            headers={"Last-Event-ID": "18446744073709551616-0"},
            auth=1,
        ),
        422,
        "each at most 2^64 - 1",
        id="last-event-id-over-64-bits",
    ),
    pytest.param(
        Req(method="GET", path="/v1/runs/{run}/events?after=1-99999999999999999999", auth=1),
        422,
        "each at most 2^64 - 1",
        id="after-over-64-bits",
    ),
    # Multipart forms
    pytest.param(
        form(upload("a.jpg", jpeg, "image/jpeg")),
        422,
        "the form has no `question` field",
        id="form-no-question",
    ),
    pytest.param(
        form(question="hi", options=DEEP_JSON.decode()),
        422,
        "`options` is not valid JSON (recursion limit exceeded",
        id="form-options-nested-too-deeply",
    ),
    pytest.param(
        form(upload("notes.txt", lambda: b"just some notes", "text/plain"), question=QUESTION),
        422,
        "image[0] (notes.txt): the data is not an image",
        id="form-text-file",
    ),
    pytest.param(
        form(question=QUESTION, image="not a file"),
        422,
        "`image` parts must be files",
        id="form-image-not-a-file",
    ),
    pytest.param(
        form(question=QUESTION, options="{max_turns: 3"),
        422,
        "`options` is not valid JSON",
        id="form-options-not-json",
    ),
    pytest.param(
        form(question=QUESTION, options='{"max_turns": 0}'),
        422,
        "options.max_turns",
        id="form-options-out-of-range",
    ),
    pytest.param(
        form(upload("a.png", png, "image/png", count=9), question=QUESTION),
        422,
        "9 images; the limit is 8",
        id="form-9-images",
    ),
    # Image bombs within the per-image limit: the request's images are bounded together,
    # the third refused from its header before it is decoded.
    pytest.param(
        form(upload("big.png", big_png, "image/png", count=3), question=QUESTION),
        422,
        "over 80,000,000 pixels together",
        id="form-pixels-over-the-request-limit",
    ),
    pytest.param(
        form(upload("big.jpg", oversized_jpeg, "image/jpeg"), question=QUESTION),
        422,
        "10,500,000 bytes; the limit is 10,000,000",
        id="form-10.5mb-image",
    ),
    pytest.param(
        Req(content=lambda: b"question=hi", content_type="multipart/form-data"),
        400,
        "boundary",
        id="form-without-boundary",
    ),
    pytest.param(
        form(upload("empty.jpg", lambda: b"", "image/jpeg"), question=QUESTION),
        422,
        "image[0] (empty.jpg): the image is empty (0 bytes)",
        id="form-empty-file",
    ),
    pytest.param(
        Req(
            files=upload("a.jpg", jpeg, "image/jpeg"),
            form={"question": QUESTION} | {f"field{n}": "x" for n in range(20)},
        ),
        400,
        "Too many fields. Maximum number of fields is 20",
        id="form-21-fields",
    ),
    pytest.param(
        form(upload("a.png", png, "image/png", count=52), question=QUESTION),
        400,
        "Too many files. Maximum number of files is 51",
        id="form-52-files",
    ),
    pytest.param(
        Req(
            files=lambda: [("images", ("a.jpg", jpeg(), "image/jpeg"))], form={"question": QUESTION}
        ),
        422,
        "images",
        id="form-images-not-image",
    ),
    pytest.param(
        form(
            lambda: [
                ("image", ("a.jpg", jpeg(), "image/jpeg")),
                ("options", ("options.json", b'{"max_turns": 0}', "application/json")),
            ],
            question=QUESTION,
        ),
        422,
        "options",
        id="form-options-as-a-file",
    ),
    # The OpenAI-compatible API
    pytest.param(
        chat(user(), {"role": "assistant", "content": "Hello."}),
        400,
        "the last message must be the user's question",
        id="chat-last-not-user",
    ),
    pytest.param(
        chat({"role": "system", "content": "Be brief."}),
        400,
        "the last message must be the user's question",
        id="chat-only-system",
    ),
    pytest.param(
        chat(user(), tools=[{"type": "function", "function": {"name": "f", "parameters": {}}}]),
        400,
        "`tools` is not supported",
        id="chat-tools",
    ),
    pytest.param(chat(user(), n=2), 400, "`n` > 1 is not supported", id="chat-n-2"),
    pytest.param(
        chat(user(), logprobs=True), 400, "`logprobs` is not supported", id="chat-logprobs"
    ),
    pytest.param(chat(user(), stop=["\n"]), 400, "`stop` is not supported", id="chat-stop"),
    pytest.param(
        chat(
            {
                "role": "user",
                "content": [
                    {"type": "image_url", "image_url": None, "uuid": "a" * 64},
                    {"type": "text", "text": "And this?"},
                ],
            }
        ),
        400,
        "images sent by `uuid` alone are not supported",
        id="chat-image-by-uuid",
    ),
    pytest.param(
        chat({"role": "user", "content": [{"type": "image_url", "image_url": None}]}),
        400,
        "messages[0].content[0].image_url: Value error, an image part without `image_url` "
        "needs the `uuid` of one sent",
        id="chat-image-without-url",
    ),
    pytest.param(
        chat(user(), modalities=["text", "audio"]),
        400,
        "only the text modality",
        id="chat-audio",
    ),
    pytest.param(
        chat(user(), model="gpt-4o"),
        404,
        "the model `gpt-4o` does not exist",
        id="chat-unknown-model",
    ),
    pytest.param(chat(), 400, "messages: List should have at least 1 item", id="chat-no-messages"),
    pytest.param(
        chat({"role": "tool", "content": "42", "tool_call_id": "call_1"}),
        400,
        "messages[0].role",
        id="chat-tool-message",
    ),
    pytest.param(
        chat(user(), max_tokens=0),
        400,
        "max_tokens: Input should be greater than or equal to 1",
        id="chat-max-tokens-0",
    ),
    pytest.param(
        chat(user("Which?", *[data_url(png(), "image/png")] * 9)),
        400,
        "9 images; the limit is 8",
        id="chat-9-images",
    ),
    pytest.param(chat(user(), temperature=3), 400, "temperature", id="chat-temperature-3"),
    pytest.param(
        chat(user(), tool_choice="required"), 400, "`tool_choice` is not supported", id="chat-tc"
    ),
    pytest.param(
        chat(user(), response_format={"type": "json_object"}),
        400,
        "`response_format` is not supported: response formats other than text",
        id="chat-json-mode",
    ),
    pytest.param(
        chat(user(), guided_json={"type": "object"}),
        400,
        "`guided_json` is not supported: guided decoding",
        id="chat-guided-json",
    ),
    pytest.param(
        Req(content=lambda: b"{", path="/v1/chat/completions"),
        400,
        "not valid JSON",
        id="chat-not-json",
    ),
    # A body of many small values, refused before it is parsed (GATEWAY_MAX_JSON_OBJECTS).
    pytest.param(
        Req(
            content=lambda: b'{"model": "hypereyes", "messages": ' + WIDE_JSON + b"}",
            path="/v1/chat/completions",
        ),
        413,
        "the JSON body has more than 4,096 objects and arrays",
        id="chat-too-many-values",
    ),
    pytest.param(
        Req(content=lambda: b'{"question": "q", "images": [' + b"1," * 70_000 + b"1]}"),
        413,
        "the JSON body has more than 65,536 values",
        id="too-many-values",
    ),
    # JSON nested past any parser's depth: a 400 that says so, not a crash.
    pytest.param(
        Req(content=lambda: DEEP_JSON, path="/v1/chat/completions"),
        400,
        "nested too deeply",
        id="chat-nested-too-deeply",
    ),
    # The whole conversation is bounded, as the policy will read it, before it counts
    # against the key (test_gateway.py checks the count).
    pytest.param(
        chat(user("x" * 9_000), {"role": "assistant", "content": "y" * 9_000}, user()),
        400,
        "the earlier exchanges are 18,0",
        id="chat-history-over-the-limit",
    ),
    pytest.param(
        Req(json=lambda _: [user()], path="/v1/chat/completions"),
        400,
        "must be a JSON object",
        id="chat-json-array",
    ),
    pytest.param(
        replace(chat(user()), auth="Bearer nope"), 401, "valid API key", id="chat-wrong-key"
    ),
    pytest.param(
        chat_image(loopback),
        400,
        "127.0.0.1: loopback",
        id="chat-image-127.0.0.1",
    ),
    pytest.param(
        chat(user("What is this?", "data:image/png;base64,@@@")),
        400,
        "not valid base64",
        id="chat-image-bad-base64",
    ),
    pytest.param(
        chat(user("   ")),
        400,
        "the question is empty",
        id="chat-empty-question",
    ),
    pytest.param(
        Req(content=over_body_limit, path="/v1/chat/completions"),
        413,
        "20,000,000 bytes",
        id="chat-body-over-20mb",
    ),
    # The Responses API
    pytest.param(respond(input=[]), 400, "input", id="responses-empty-input"),
    pytest.param(respond(input=42), 400, "input", id="responses-input-a-number"),
    pytest.param(
        respond(input=[{"role": "user", "content": [{"type": "input_file", "file_id": "f"}]}]),
        400,
        "input",
        id="responses-input-file",
    ),
    pytest.param(
        respond(input=[{"role": "user", "content": [{"type": "input_image", "file_id": "f"}]}]),
        400,
        "files by `file_id` are not supported",
        id="responses-image-by-file-id",
    ),
    pytest.param(
        respond(input=input_image(data_url(oversized_jpeg()))),
        400,
        "over the limit of 10,000,000 bytes",
        id="responses-image-over-10mb",
    ),
    pytest.param(
        respond(input=input_image("http://127.0.0.1/a.jpg")),
        400,
        "127.0.0.1: loopback",
        id="responses-image-127.0.0.1",
    ),
    pytest.param(
        respond(
            input=[{"role": "user", "content": "Hi?"}, {"role": "assistant", "content": "Hello."}]
        ),
        400,
        "the last message must be the user's question",
        id="responses-last-not-user",
    ),
    pytest.param(
        respond(tools=[{"type": "web_search"}]),
        400,
        "`tools` is not supported",
        id="responses-tools",
    ),
    pytest.param(
        respond(text={"format": {"type": "json_object"}}),
        400,
        "`text` is not supported: output formats other than text",
        id="responses-json-format",
    ),
    pytest.param(
        respond(previous_response_id="resp_" + "0" * 32),
        404,
        "to continue",
        id="responses-unknown-previous",
    ),
    pytest.param(
        respond(previous_response_id="{response}"),
        404,
        "another key's",
        id="responses-another-keys-previous",
    ),
    pytest.param(respond(model="gpt-4o"), 404, "does not exist", id="responses-unknown-model"),
    pytest.param(respond(max_output_tokens=0), 400, "max_output_tokens", id="responses-0-tokens"),
    pytest.param(
        Req(method="GET", path="/v1/responses/{response}"),
        404,
        "another key's",
        id="responses-another-keys",
    ),
    pytest.param(
        Req(method="POST", path="/v1/responses/{response}/cancel"),
        404,
        "another key's",
        id="responses-cancel-another-keys",
    ),
    pytest.param(
        Req(method="GET", path="/v1/responses/run_abc"),
        404,
        "starts with `resp_`",
        id="responses-not-a-response-id",
    ),
    pytest.param(
        Req(method="GET", path="/v1/responses/{response}?starting_after=-2"),
        400,
        "starting_after",
        id="responses-starting-after-minus-2",
    ),
]


def response_of(run_id: str) -> str:
    return "resp_" + run_id.removeprefix("run_")


async def send(client: httpx.AsyncClient, hx: Stack, req: Req, run_id: str) -> httpx.Response:
    headers = dict(req.headers)
    if isinstance(req.auth, int):
        headers |= hx.headers(req.auth)
    elif isinstance(req.auth, str):
        headers["Authorization"] = req.auth
    kwargs: dict[str, Any] = {}
    content_type = req.content_type
    if req.json is not None:  # `{response}` in it: another key's response
        body = json.dumps(req.json(hx)).replace("{response}", response_of(run_id))
        kwargs["content"] = body.encode()
        content_type = "application/json" if content_type is None else content_type
    elif req.content is not None:
        kwargs["content"] = req.content()
        content_type = "application/json" if content_type is None else content_type
    elif req.chunks is not None:
        chunks = req.chunks

        async def stream() -> AsyncIterator[bytes]:
            for chunk in chunks():
                yield chunk

        kwargs["content"] = stream()
        content_type = "application/json"
    elif req.files is not None:
        kwargs["files"] = req.files()
        kwargs["data"] = req.form or {}
    if content_type:
        headers["Content-Type"] = content_type
    path = req.path.format(run=run_id, response=response_of(run_id))
    return await client.request(req.method, path, headers=headers, **kwargs)


@pytest.mark.parametrize(("req", "status", "fragment"), CASES)
async def test_a_bad_request_is_refused_and_leaves_nothing_behind(
    request: pytest.FixtureRequest,
    hx: Stack,
    http: httpx.AsyncClient,
    aredis: Redis,
    req: Req,
    status: int,
    fragment: str,
) -> None:
    body = json.dumps(req.json(hx)) if req.json is not None else ""
    other = any("{run}" in text or "{response}" in text for text in (req.path, body))
    run_id = request.getfixturevalue("other_run") if other else "run_unused"
    before = await stored(aredis)
    response = await send(http, hx, req, run_id)

    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/json"), response.text
    assert "Traceback" not in response.text and 'File "' not in response.text
    error = response.json()["error"]
    assert isinstance(error["message"], str) and fragment in error["message"], error
    if req.path.startswith(("/v1/chat/", "/v1/responses")):  # OpenAI's, for the SDK to raise
        assert set(error) == {"message", "type", "param", "code"}, error
        assert error["type"] == "invalid_request_error", error
    else:
        assert isinstance(error["type"], str), error
    if status == 401:
        assert response.headers["www-authenticate"] == "Bearer"

    assert await aredis.xlen(STREAM) == 0, "queued despite the refusal"
    backlog = await OrchestratorClient(aredis).backlog()
    assert (backlog.waiting, backlog.running) == (0, 0)
    assert await stored(aredis) - before == set(), "stored despite the refusal"


async def test_the_checks_see_what_a_good_request_leaves(
    hx: Stack, http: httpx.AsyncClient, aredis: Redis
) -> None:
    """The control: a good request is answered, and leaves a run, its image, a session and
    (while it runs) a queue entry: what the table's checks look for."""
    photo = encode(Image.new("RGB", (64, 48), (1, 2, 3)), "JPEG")  # an image no row sent
    before = await stored(aredis)
    response = await send(http, hx, ask_data(lambda: photo), "run_unused")
    assert response.status_code == 200, response.text
    answer = response.json()
    left = await stored(aredis) - before
    assert run_key(answer["id"]) in left
    assert f"hx:session:{answer['session_id']}" in left
    assert f"hx:img:{hashlib.sha256(photo).hexdigest()}" in left


@pytest.mark.parametrize(
    ("content_type", "partial"),
    [
        ("application/json", b'{"question": "Who is it?", "images": [{"data": "' + b"A" * 4000),
        (
            "multipart/form-data; boundary=hx",
            b"--hx\r\nContent-Disposition: form-data; name=question\r\n\r\nWho is it?\r\n"
            b'--hx\r\nContent-Disposition: form-data; name=image; filename="a.jpg"\r\n'
            b"Content-Type: image/jpeg\r\n\r\n" + b"\xff\xd8" * 2000,
        ),
    ],
    ids=["json", "multipart"],
)
async def test_a_client_hanging_up_mid_upload_is_one_line_of_log_and_leaves_nothing(
    hx: Stack, aredis: Redis, content_type: str, partial: bytes
) -> None:
    (gateway,) = [proc for proc in hx.procs if proc.name == "gateway"]
    said = len(gateway.log())
    before = await stored(aredis)
    host, _, port = hx.gateway.removeprefix("http://").rpartition(":")
    _, writer = await asyncio.open_connection(host, int(port))
    head = (
        f"POST /v1/ask HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {hx.keys[2]}\r\n"
        f"Content-Type: {content_type}\r\nContent-Length: 1000000\r\n\r\n"
    )
    writer.write(head.encode() + partial)  # then hangs up, most of the body unsent
    await writer.drain()
    writer.close()
    await writer.wait_closed()

    async def told() -> bool:
        return any(what in gateway.log()[said:] for what in ("hung up", "ClientDisconnect"))

    await eventually(told, timeout_s=10, what="the gateway to log the hang-up")
    lines = gateway.log()[said:].splitlines()
    assert not [line for line in lines if "ERROR" in line or "Traceback" in line], lines
    hung_up = [line for line in lines if "hung up" in line]
    assert len(hung_up) == 1 and " INFO " in hung_up[0] and "POST /v1/ask" in hung_up[0], lines
    assert await aredis.xlen(STREAM) == 0, "queued despite the hang-up"
    backlog = await OrchestratorClient(aredis).backlog()
    assert (backlog.waiting, backlog.running) == (0, 0)
    assert await stored(aredis) - before == set(), "stored despite the hang-up"
    async with httpx.AsyncClient(base_url=hx.gateway) as http:
        metrics = (await http.get("/metrics")).text
    assert 'hypereyes_gateway_requests_total{code="500",route="/v1/ask"}' not in metrics
