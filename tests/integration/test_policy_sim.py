"""policy-sim as a real uvicorn process, spoken to with the `openai` SDK, as vLLM would be."""

import base64
import io
import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import openai
import pytest
from PIL import Image

from demo.mosaics import grid
from hypereyes.protocol import observations as obs
from hypereyes.protocol.actions import parse_turn
from hypereyes_harness.procs import SERVICE_AUTH, SERVICE_TOKEN, start_policy_sim
from hypereyes_harness.supervisor import Process
from hypereyes_policy_sim import requestlog
from hypereyes_search.settings import DEMO_CORPUS_DIR

pytestmark = pytest.mark.procs  # policy-sim as a process

MODEL = "hypereyes-policy-sim"
STOPS = ["</tool_call>", "</answer>"]
EXTRA = {"include_stop_str_in_output": True}

SimFactory = Callable[..., str]


@pytest.fixture
def start_sim() -> Iterator[SimFactory]:
    started: list[Process] = []

    def start(**env: str | float) -> str:
        proc, url = start_policy_sim({k: str(v) for k, v in env.items()})
        started.append(proc)
        return f"{url}/v1"

    yield start
    for proc in started:
        proc.stop()


def mosaic(names: list[str], columns: int) -> Image.Image:
    return grid([Image.open(DEMO_CORPUS_DIR / "images" / name) for name in names], columns)


def data_url(image: Image.Image) -> str:
    out = io.BytesIO()
    image.save(out, format="PNG")
    return "data:image/png;base64," + base64.b64encode(out.getvalue()).decode()


def user_turn(image: Image.Image, question: str) -> dict[str, Any]:
    return {
        "role": "user",
        "content": [
            {"type": "image_url", "image_url": {"url": data_url(image)}},
            {"type": "text", "text": question},
        ],
    }


def _encoded(image: Image.Image, fmt: str) -> bytes:
    out = io.BytesIO()
    image.save(out, format=fmt)
    return out.getvalue()


def _as_url(data: bytes, kind: str = "png") -> str:
    return f"data:image/{kind};base64," + base64.b64encode(data).decode()


def _png_header(width: int, height: int) -> str:
    return _as_url(_encoded(Image.new("1", (width, height)), "PNG"))


def _tiff() -> str:
    return _as_url(_encoded(Image.new("RGB", (8, 8)), "TIFF"), "tiff")


def _truncated_png() -> str:
    full = _encoded(Image.effect_noise((64, 64), 40).convert("RGB"), "PNG")
    return _as_url(full[: len(full) // 2])


class Item:
    def __init__(self, title: str, content: str, score: float) -> None:
        self.title, self.content, self.score = title, content, score


async def test_the_heuristic_searches_every_mosaic_cell_then_reads_then_answers(
    start_sim: SimFactory,
) -> None:
    client = openai.AsyncOpenAI(base_url=start_sim(), api_key=SERVICE_TOKEN, max_retries=0)
    question = "Which of these two people flew on a Space Shuttle?"
    messages: list[Any] = [
        {"role": "system", "content": "system prompt"},
        user_turn(mosaic(["astronaut.jpg", "grace_hopper.jpg"], columns=2), question),
    ]
    first = await client.chat.completions.create(
        model=MODEL, messages=messages, stop=STOPS, temperature=0, extra_body=EXTRA
    )
    text = first.choices[0].message.content or ""
    assert text.endswith("</tool_call>")
    call = parse_turn(text).tool_calls[0]
    assert call.name == "image_search" and len(call.arguments["area"]) == 2
    left, right = call.arguments["area"]
    assert left[0] < 0.1 and 0.4 < left[2] < 0.55 and right[0] > 0.45 and right[2] > 0.9
    assert first.usage is not None and first.usage.prompt_tokens > 100  # the image counts

    regions = [
        obs.RegionOutcome("img_1", [Item("Eileen Collins", "NASA astronaut.", 0.95)]),
        obs.RegionOutcome("img_2", [Item("Grace Hopper", "US Navy officer.", 0.9)]),
    ]
    observation = obs.tool_response(
        obs.HYPEREYES, obs.region_results(obs.HYPEREYES, regions), question=question, calls_left=7
    )
    messages += [{"role": "assistant", "content": text}, {"role": "user", "content": observation}]
    second = await client.chat.completions.create(
        model=MODEL, messages=messages, stop=STOPS, extra_body=EXTRA
    )
    read = parse_turn(second.choices[0].message.content or "").tool_calls[0]
    assert read.name == "text_search"
    assert read.arguments["input"] == [  # each title with the question's keywords
        "Eileen Collins two people flew Space Shuttle",
        "Grace Hopper two people flew Space Shuttle",
    ]

    collins = "Collins was a test pilot. Collins flew four Space Shuttle missions."
    hopper = "Hopper was a computer pioneer. She never flew a Shuttle."
    pages = [Item("Eileen Collins", collins, 0.9), Item("Grace Hopper", hopper, 0.9)]
    queries = read.arguments["input"]
    results = obs.text_results(
        obs.HYPEREYES, [(q, [page]) for q, page in zip(queries, pages, strict=True)]
    )
    messages += [
        {"role": "assistant", "content": second.choices[0].message.content},
        {
            "role": "user",
            "content": obs.tool_response(obs.HYPEREYES, results, question=question, calls_left=6),
        },
    ]
    third = await client.chat.completions.create(
        model=MODEL, messages=messages, stop=STOPS, extra_body=EXTRA
    )
    answer = parse_turn(third.choices[0].message.content or "")
    assert answer.kind == "answer"
    # Every entity, by the image search's title, with its sentence closest to the question.
    assert answer.answer == (
        "Eileen Collins: Collins flew four Space Shuttle missions; "
        "Grace Hopper: She never flew a Shuttle"
    )


async def test_a_single_photo_is_searched_whole(start_sim: SimFactory) -> None:
    client = openai.AsyncOpenAI(base_url=start_sim(), api_key=SERVICE_TOKEN, max_retries=0)
    photo = Image.open(DEMO_CORPUS_DIR / "images" / "rocket.jpg")
    messages: Any = [user_turn(photo, "What is launching?")]
    reply = await client.chat.completions.create(
        model=MODEL, messages=messages, stop=STOPS, extra_body=EXTRA
    )
    call = parse_turn(reply.choices[0].message.content or "").tool_calls[0]
    assert call.arguments == {"image_id": "img_0"}


async def test_an_image_sent_with_a_uuid_may_be_named_by_it_alone_as_vllm_allows(
    start_sim: SimFactory,
) -> None:
    client = openai.AsyncOpenAI(base_url=start_sim(), api_key=SERVICE_TOKEN, max_retries=0)
    full: Any = [user_turn(mosaic(["coins.jpg", "coffee.jpg"], 2), "What?")]
    full[0]["content"][0]["uuid"] = "mosaic-1"
    lean: Any = [json.loads(json.dumps(full[0]))]
    lean[0]["content"][0]["image_url"] = None
    first = await client.chat.completions.create(model=MODEL, messages=full, stop=STOPS)
    again = await client.chat.completions.create(model=MODEL, messages=lean, stop=STOPS)
    assert again.choices[0].message.content == first.choices[0].message.content
    assert again.usage == first.usage  # the image's tokens counted as before
    lean[0]["content"][0]["uuid"] = "never-sent"
    with pytest.raises(openai.BadRequestError) as refused:
        await client.chat.completions.create(model=MODEL, messages=lean, stop=STOPS)
    assert "Cache miss for image at index 0 but data is not provided." in str(refused.value)


async def test_streaming_gives_the_same_completion_and_usage_last(start_sim: SimFactory) -> None:
    client = openai.AsyncOpenAI(base_url=start_sim(), api_key=SERVICE_TOKEN, max_retries=0)
    messages: Any = [user_turn(mosaic(["coins.jpg", "coffee.jpg", "chelsea.jpg"], 3), "What?")]
    plain = await client.chat.completions.create(
        model=MODEL, messages=messages, stop=STOPS, extra_body=EXTRA
    )
    stream = await client.chat.completions.create(
        model=MODEL,
        messages=messages,
        stop=STOPS,
        extra_body=EXTRA,
        stream=True,
        stream_options={"include_usage": True},
    )
    chunks = [chunk async for chunk in stream]
    streamed = "".join(c.choices[0].delta.content or "" for c in chunks if c.choices)
    assert streamed == plain.choices[0].message.content
    assert chunks[-1].choices == [] and chunks[-1].usage == plain.usage
    assert [c.choices[0].finish_reason for c in chunks if c.choices][-1] == "stop"


async def test_hidden_reasoning_tokens_are_counted_and_take_their_time(
    start_sim: SimFactory,
) -> None:
    """SIM_REASONING_TOKENS lengthens a turn as a reasoning model's would: its tokens are
    in `completion_tokens` and generated at SIM_ITL_MS each, while the text is the same."""
    plain = openai.AsyncOpenAI(base_url=start_sim(), api_key=SERVICE_TOKEN, max_retries=0)
    thinking = openai.AsyncOpenAI(
        base_url=start_sim(SIM_REASONING_TOKENS=100, SIM_ITL_MS=3),
        api_key=SERVICE_TOKEN,
        max_retries=0,
    )
    messages: Any = [user_turn(mosaic(["coins.jpg", "coffee.jpg"], 2), "What?")]
    short = await plain.chat.completions.create(model=MODEL, messages=messages, stop=STOPS)
    for stream in (False, True):
        started = time.monotonic()
        if stream:
            chunks = [
                chunk
                async for chunk in await thinking.chat.completions.create(
                    model=MODEL,
                    messages=messages,
                    stop=STOPS,
                    stream=True,
                    stream_options={"include_usage": True},
                )
            ]
            text = "".join(c.choices[0].delta.content or "" for c in chunks if c.choices)
            usage = chunks[-1].usage
        else:
            reply = await thinking.chat.completions.create(
                model=MODEL, messages=messages, stop=STOPS
            )
            text, usage = reply.choices[0].message.content or "", reply.usage
        # 100 hidden tokens at 3 ms each: the turn takes at least 0.3 s (a lower bound).
        assert time.monotonic() - started >= 0.3
        assert text == short.choices[0].message.content
        assert usage is not None and short.usage is not None
        assert usage.completion_tokens == short.usage.completion_tokens + 100


async def test_the_script_policy_replays_turns_by_question(
    start_sim: SimFactory, tmp_path: Path
) -> None:
    turns = [
        '<reason>a</reason><tool_call>{"name": "text_search", "arguments": '
        '{"input": ["x"]}}</tool_call>',
        "<reason>b</reason><answer>42</answer>",
    ]
    script = tmp_path / "script.jsonl"
    script.write_text(json.dumps({"question": "What is the answer?", "turns": turns}) + "\n")
    client = openai.AsyncOpenAI(
        base_url=start_sim(SIM_POLICY="script", SIM_SCRIPT=script),
        api_key=SERVICE_TOKEN,
        max_retries=0,
    )
    messages: list[Any] = [{"role": "user", "content": "What is the answer?"}]
    first = await client.chat.completions.create(model=MODEL, messages=messages)
    assert first.choices[0].message.content == turns[0]
    messages += [{"role": "assistant", "content": turns[0]}, {"role": "user", "content": "obs"}]
    second = await client.chat.completions.create(model=MODEL, messages=messages)
    assert second.choices[0].message.content == turns[1]
    with pytest.raises(openai.BadRequestError, match="the script has no question"):
        await client.chat.completions.create(
            model=MODEL, messages=[{"role": "user", "content": "?"}]
        )


async def test_vllm_style_errors(start_sim: SimFactory) -> None:
    client = openai.AsyncOpenAI(
        base_url=start_sim(SIM_MAX_MODEL_LEN=50), api_key=SERVICE_TOKEN, max_retries=0
    )
    with pytest.raises(openai.NotFoundError, match="The model `gpt-4o` does not exist"):
        await client.chat.completions.create(
            model="gpt-4o", messages=[{"role": "user", "content": "hi"}]
        )
    with pytest.raises(openai.BadRequestError, match="maximum context length is 50 tokens"):
        await client.chat.completions.create(
            model=MODEL, messages=[{"role": "user", "content": "x" * 400}]
        )
    with pytest.raises(openai.BadRequestError, match="messages"):
        await client.chat.completions.create(model=MODEL, messages=[])
    for bad, message in (
        (_png_header(20000, 20000), "the limit is 40,000,000"),
        (_tiff(), "allowed format"),
        (_truncated_png(), "truncated or corrupt"),
    ):
        with pytest.raises(openai.BadRequestError, match=message):
            await client.chat.completions.create(
                model=MODEL,
                messages=[
                    {"role": "user", "content": [{"type": "image_url", "image_url": {"url": bad}}]}
                ],
            )
    with pytest.raises(openai.BadRequestError, match="you requested 60 tokens"):
        await client.chat.completions.create(
            model=MODEL, messages=[{"role": "user", "content": "hi"}], max_tokens=55
        )
    with pytest.raises(openai.BadRequestError, match="base64 data URLs only"):
        await client.chat.completions.create(
            model=MODEL,
            messages=[
                {
                    "role": "user",
                    "content": [
                        {"type": "image_url", "image_url": {"url": "https://example.org/a.png"}}
                    ],
                }
            ],
        )


async def test_fault_injection_and_vllm_metrics(start_sim: SimFactory) -> None:
    base = start_sim(SIM_ERROR_RATE=1, SIM_ERROR_STATUS=429)
    client = openai.AsyncOpenAI(base_url=base, api_key=SERVICE_TOKEN, max_retries=0)
    with pytest.raises(openai.RateLimitError):
        await client.chat.completions.create(
            model=MODEL, messages=[{"role": "user", "content": "hi"}]
        )
    malformed_base = start_sim(SIM_MALFORMED_RATE=1)
    malformed = openai.AsyncOpenAI(base_url=malformed_base, api_key=SERVICE_TOKEN)
    reply = await malformed.chat.completions.create(
        model=MODEL, messages=[{"role": "user", "content": "What is the tallest tower?"}]
    )
    assert parse_turn(reply.choices[0].message.content or "").kind == "malformed"
    metrics = httpx.get(base.removesuffix("/v1") + "/metrics").text
    assert 'hypereyes_policy_sim_injected_faults_total{kind="error"} 1.0' in metrics
    models = await client.models.list()
    assert [m.id for m in models.data] == [MODEL]
    text = httpx.get(malformed_base.removesuffix("/v1") + "/metrics").text
    for name in (
        "vllm:prompt_tokens_total",
        "vllm:generation_tokens_total",
        "vllm:time_to_first_token_seconds_bucket",
        "vllm:num_requests_running",
        "vllm:e2e_request_latency_seconds_count",
        "vllm:request_success_total",
    ):
        assert name in text


async def test_faults_change_while_it_runs_and_every_answer_is_logged(
    start_sim: SimFactory, tmp_path: Path
) -> None:
    log = tmp_path / "answered.jsonl"
    base = start_sim(SIM_CONTROL="true", SIM_REQUEST_LOG=log)
    control = base.removesuffix("/v1") + "/_control/faults"
    client = openai.AsyncOpenAI(base_url=base, api_key=SERVICE_TOKEN, max_retries=0)
    first = [{"role": "user", "content": "What is the tallest tower? [tag-1]"}]
    reply = await client.chat.completions.create(model=MODEL, messages=first)  # type: ignore[arg-type]
    said = reply.choices[0].message.content or ""

    burst = {"error_rate": 1, "error_status": 503}
    assert httpx.put(control, json=burst, headers=SERVICE_AUTH).json()["error_status"] == 503
    later = [*first, {"role": "assistant", "content": said}, {"role": "user", "content": "go"}]
    with pytest.raises(openai.InternalServerError):
        await client.chat.completions.create(model=MODEL, messages=later)  # type: ignore[arg-type]
    httpx.put(control, json={}, headers=SERVICE_AUTH).raise_for_status()
    assert httpx.get(control, headers=SERVICE_AUTH).json()["error_rate"] == 0
    await client.chat.completions.create(model=MODEL, messages=later)  # type: ignore[arg-type]
    assert httpx.put(control, json={"error_rate": 2}, headers=SERVICE_AUTH).status_code == 400

    # The refused request is not in the log: only what was answered, in order.
    answered = requestlog.read(log)
    assert [a.history for a in answered] == [[], [requestlog.digest(said)]]
    assert answered[0].user.endswith("[tag-1]") and answered[0].answer == said
    assert answered[0].prompt_tokens == reply.usage.prompt_tokens  # type: ignore[union-attr]


async def test_without_control_the_faults_are_fixed(start_sim: SimFactory) -> None:
    base = start_sim()
    control = base.removesuffix("/v1") + "/_control/faults"
    assert httpx.put(control, json={}, headers=SERVICE_AUTH).status_code in (
        404,
        405,
    )
