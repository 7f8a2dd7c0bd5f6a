"""The orchestrator against the real engine: vLLM's OpenAI server on the CPU serving a tiny
randomly initialised Qwen3-VL (tests/vllm/), the search adapter on the demo corpus.

`make test-vllm` runs this tier (marker `vllm`, left out of `make test`). Constrained
decoding (the action grammar) lets random weights drive real runs.
"""

import base64
import contextlib
import os
import subprocess
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from demo.mosaics import HERE, MOSAICS
from hypereyes.protocol.observations import PROFILES
from hypereyes_api.runs import RunOptions, RunResult
from hypereyes_harness.procs import SERVICE_AUTH, SERVICE_TOKEN, start_search_adapter
from hypereyes_harness.stack import stack
from hypereyes_harness.supervisor import Process, free_port, wait_until
from hypereyes_orchestrator.engine import Engine
from hypereyes_orchestrator.policy import PolicyClient
from hypereyes_orchestrator.settings import OrchestratorSettings
from hypereyes_search.client import SearchClient
from tests.policy_media import images_sent, spent

# The first test pays for the session fixture — verifying the environment, building the
# checkpoint and vLLM's start (its own deadline: 240 s) — all within pytest's timeout.
pytestmark = [pytest.mark.vllm, pytest.mark.timeout(600)]
VLLM = Path(__file__).parent
MODEL = "tiny-qwen3-vl"
BLOCK_SIZE = 32
"""serve.sh's KV block size: the prefix cache reuses whole blocks."""
ENV_DIR = Path(os.environ.get("HYPEREYES_VLLM_ENV", Path.home() / ".cache/hypereyes/vllm-cpu-env"))


@contextlib.contextmanager
def serve(tmp: Path, *extra: str) -> Iterator[str]:
    """vLLM started by serve.sh (with `extra` flags), healthy; stopped by its pid after."""
    port = free_port()
    pid_file, log_file = tmp / f"vllm-{port}.pid", tmp / f"vllm-{port}.log"
    began = time.monotonic()
    serve = ["bash", str(VLLM / "serve.sh"), "--port", str(port), "--pid-file", str(pid_file)]
    # Its OpenAI API needs the service token, as deploy/vllm/serve.sh sets it up.
    flags = ["--api-key", SERVICE_TOKEN, *extra]
    subprocess.run([*serve, "--log-file", str(log_file), "--", *flags], check=True)
    url = f"http://127.0.0.1:{port}"
    try:

        def healthy() -> bool:
            try:
                return httpx.get(f"{url}/health", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_until(healthy, timeout_s=240, what=f"vLLM at {url} (log: {log_file})")
        print(f"\nvLLM {' '.join(extra)} healthy in {time.monotonic() - began:.1f} s")
        yield url
    finally:
        subprocess.run(["bash", str(VLLM / "stop.sh"), "--pid-file", str(pid_file)], check=False)


@pytest.fixture(scope="session")
def vllm_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Set up (or reuse) the environment and checkpoint, then start vLLM."""
    subprocess.run(["bash", str(VLLM / "setup_env.sh")], check=True)
    python = str(ENV_DIR / "bin/python")
    subprocess.run([python, str(VLLM / "build_checkpoint.py")], check=True)
    with serve(tmp_path_factory.mktemp("vllm")) as url:
        yield url


@pytest.fixture(scope="module")
def adapter(redis_url: str) -> Iterator[str]:
    proc: Process
    proc, url = start_search_adapter({"REDIS_URL": redis_url})
    yield url
    proc.stop()


@pytest.fixture
async def engine(vllm_url: str, adapter: str) -> AsyncIterator[Any]:
    clients: list[Any] = []

    def make(
        constrained: bool = True,
        max_chars: int = 60,
        media_by_uuid: bool = True,
        url: str = vllm_url,
    ) -> Engine:
        settings = OrchestratorSettings(
            POLICY_URL=f"{url}/v1",
            POLICY_MEDIA_BY_UUID=media_by_uuid,
            POLICY_MODEL=MODEL,
            POLICY_RETRY_S=0,
            POLICY_TIMEOUT_S=120,
            POLICY_CONSTRAINED_DECODING="actions" if constrained else "off",
            POLICY_CONSTRAINED_MAX_CHARS=max_chars,
        )
        policy, search = PolicyClient(settings), SearchClient(adapter)
        clients.extend([policy, search])
        return Engine(policy, search)

    yield make
    for client in clients:
        await client.aclose()


def metrics(url: str) -> dict[str, float]:
    values: dict[str, float] = {}
    for line in httpx.get(f"{url}/metrics").text.splitlines():
        if line.startswith("vllm:") and " " in line:
            name, _, value = line.rpartition(" ")
            key = name.split("{")[0]
            values[key] = values.get(key, 0.0) + float(value)
    return values


def image() -> bytes:
    return (HERE / MOSAICS[0].file).read_bytes()


OPTIONS = RunOptions(max_turns=3, max_tool_calls=2, max_tokens_per_turn=512, seed=0)


async def test_a_run_completes_against_real_vllm_and_its_counts_are_vllms(
    engine: Any, vllm_url: str
) -> None:
    before = metrics(vllm_url)
    result = await engine().run(MOSAICS[0].question, [image()], OPTIONS)
    after = metrics(vllm_url)
    turns = result.trajectory
    assert result.status == "completed", (result.error, [t.raw for t in turns])
    assert turns[-1].kind == "answer"
    for turn in turns[:-1]:  # a tool call ends at its stop string, kept in the output
        assert turn.kind == "tool_calls" and turn.raw.endswith("</tool_call>")
        assert turn.finish_reason == "stop"
    # The run's token counts are vLLM's own.
    assert result.usage.prompt_tokens == after["vllm:prompt_tokens_total"] - before.get(
        "vllm:prompt_tokens_total", 0
    )
    assert result.usage.completion_tokens == after["vllm:generation_tokens_total"] - before.get(
        "vllm:generation_tokens_total", 0
    )
    # Turn 2 and later reuse the earlier turns' KV cache: all of the previous prompt is
    # served from the prefix cache, up to the last partial block.
    later = turns[1:]
    for previous, turn in zip(turns, later, strict=False):
        assert (turn.cached_prompt_tokens or 0) >= previous.prompt_tokens - BLOCK_SIZE
    cached = sum(t.cached_prompt_tokens or 0 for t in later)
    prompt = sum(t.prompt_tokens for t in later)
    print(f"\nprefix-cache hits after turn 1: {cached}/{prompt} = {cached / prompt:.2f} (goal 0.8)")
    mm_hits = after.get("vllm:mm_cache_hits_total", 0) - before.get("vllm:mm_cache_hits_total", 0)
    assert mm_hits >= len(later)  # the image is not processed again each turn
    user = result.messages[1]["content"]
    assert user[0]["image_url"]["url"].startswith("data:image/jpeg;base64,")
    assert len(user[0]["uuid"]) == 64


def images_per_turn(result: RunResult) -> list[int]:
    """How many images the conversation holds at each turn."""
    counts, attached = [], 1
    for turn in result.trajectory:
        counts.append(attached)
        attached += len(turn.attached)
    return counts


async def test_later_turns_name_their_images_by_uuid_and_complete_as_with_the_bytes(
    engine: Any,
) -> None:
    """At temperature 0 a run whose later turns carry no image bytes generates what the
    same run sending every image each turn does: vLLM builds the same prompt from its cache."""
    before = images_sent()
    lean = await engine().run(MOSAICS[0].question, [image()], OPTIONS)
    lean_sent = spent(before)
    before = images_sent()
    full = await engine(media_by_uuid=False).run(MOSAICS[0].question, [image()], OPTIONS)
    full_sent = spent(before)
    assert lean.status == full.status == "completed", (lean.error, full.error)
    assert len(lean.trajectory) >= 2  # at least one turn after the first
    assert [(t.raw, t.prompt_tokens) for t in lean.trajectory] == [
        (t.raw, t.prompt_tokens) for t in full.trajectory
    ]
    per_turn = images_per_turn(full)
    # By uuid: each image's bytes went once; every later mention by uuid alone.
    assert lean_sent == {"data": lean.images, "uuid": sum(per_turn) - lean.images, "resends": 0}
    assert full_sent == {"data": sum(per_turn), "uuid": 0, "resends": 0}


async def test_a_vllm_without_its_processor_cache_gets_the_images_again(
    engine: Any, tmp_path: Path
) -> None:
    """vLLM with `--mm-processor-cache-gb 0` holds no image between turns (as after a
    restart, or on another replica): each later turn is refused and sent again with the
    bytes, and the run completes as it does with them."""
    expected = await engine(media_by_uuid=False).run(MOSAICS[0].question, [image()], OPTIONS)
    with serve(tmp_path, "--mm-processor-cache-gb", "0") as uncached:
        before = images_sent()
        result = await engine(url=uncached).run(MOSAICS[0].question, [image()], OPTIONS)
    assert result.status == "completed", result.error
    assert [t.raw for t in result.trajectory] == [t.raw for t in expected.trajectory]
    turns = len(result.trajectory)
    assert spent(before) == {
        "data": sum(images_per_turn(result)),
        "uuid": 0,
        "resends": turns - 1,
    }


async def test_streamed_usage_equals_the_plain_usage(vllm_url: str) -> None:
    body = {
        "model": MODEL,
        "messages": [{"role": "user", "content": "Who is in the picture?"}],
        "max_tokens": 32,
        "temperature": 0,
        "seed": 0,
    }
    async with httpx.AsyncClient(base_url=vllm_url, timeout=60, headers=SERVICE_AUTH) as http:
        refused = await http.post("/v1/chat/completions", json=body, headers={"Authorization": ""})
        assert refused.status_code == 401  # vLLM's --api-key, as the service token
        plain = (await http.post("/v1/chat/completions", json=body)).json()["usage"]
        streamed = None
        stream_body = {**body, "stream": True, "stream_options": {"include_usage": True}}
        async with http.stream("POST", "/v1/chat/completions", json=stream_body) as response:
            async for line in response.aiter_lines():
                if line.startswith("data: {") and '"usage":{' in line.replace(" ", ""):
                    streamed = httpx.Response(200, content=line[6:]).json()["usage"]
    assert streamed is not None
    assert (streamed["prompt_tokens"], streamed["completion_tokens"]) == (
        plain["prompt_tokens"],
        plain["completion_tokens"],
    )


async def test_unconstrained_random_weights_get_a_repair_turn_then_fail(engine: Any) -> None:
    options = RunOptions(max_turns=3, max_tool_calls=2, max_tokens_per_turn=48, seed=0)
    result = await engine(constrained=False).run("What is this?", [image()], options)
    kinds = [t.kind for t in result.trajectory]
    assert kinds == ["malformed", "malformed"], [t.raw for t in result.trajectory]
    assert result.trajectory[0].observation is not None  # the repair message
    assert result.status == "failed" and (result.error or "").startswith("two malformed turns")


async def test_the_budget_end_asks_for_the_answer_and_gets_it(engine: Any) -> None:
    options = RunOptions(max_turns=2, max_tool_calls=1, max_tokens_per_turn=512, seed=1)
    result = await engine().run(MOSAICS[0].question, [image()], options)
    assert result.status == "completed" and len(result.trajectory) <= 2
    if len(result.trajectory) == 2:  # it called a tool first: the hint, then the answer
        observation = result.trajectory[0].observation or ""
        assert PROFILES["hypereyes"].hint_none_left in observation
        assert result.trajectory[1].kind == "answer"


def test_a_run_through_the_gateway_completes_against_real_vllm(vllm_url: str) -> None:
    worker = {
        "POLICY_MODEL": MODEL,
        "POLICY_CONSTRAINED_DECODING": "actions",
        "POLICY_CONSTRAINED_MAX_CHARS": "60",
    }
    with stack(policy_url=f"{vllm_url}/v1", worker_env=worker) as hx:
        jpeg = base64.b64encode(image()).decode()
        body = {
            "question": MOSAICS[0].question,
            "images": [{"data": jpeg}],
            "options": {"max_turns": 3, "max_tool_calls": 2, "include_trajectory": True},
        }
        answer = httpx.post(f"{hx.gateway}/v1/ask", json=body, headers=hx.headers(), timeout=180)
    run = answer.json()
    assert answer.status_code == 200 and run["status"] == "completed", run
    assert run["usage"]["prompt_tokens"] == sum(t["prompt_tokens"] for t in run["trajectory"])
