"""Smoke-test a running tiny-Qwen3-VL vLLM server (started by serve.sh).

    python tests/vllm/smoke.py [--base-url http://127.0.0.1:8011] [--wait 120]

Runs with any python that has httpx (the project's .venv is fine); the PNG is
made with the standard library. Steps:
  1. wait for GET /health (prints how long it took);
  2. one chat completion with a base64 PNG and a `structured_outputs` regex for
     the action grammar, stop=["</tool_call>", "</answer>"] and
     include_stop_str_in_output=true; checks the text is one well-formed
     <reason>...</reason><tool_call>{json}</tool_call> and prints text, usage,
     latency;
  3. the same request again (should hit the prefix and multimodal caches);
  4. the same request streamed with stream_options.include_usage (usage must
     arrive in the last chunk);
  5. prints the relevant /metrics counters and their change over the run.
Exits 1 with a message on the first failed check.
"""

from __future__ import annotations

import argparse
import base64
import json
import re
import struct
import sys
import time
import zlib
from typing import Any

import httpx

MODEL = "tiny-qwen3-vl"
ACTION_REGEX = (
    r'<reason>[^<]{1,200}</reason><tool_call>\{"name": "text_search", '
    r'"arguments": \{"input": \["[a-z ]{1,30}"\]\}\}</tool_call>'
)
METRICS = (
    "vllm:prompt_tokens_total",
    "vllm:generation_tokens_total",
    "vllm:request_success_total",
    "vllm:prefix_cache_queries_total",
    "vllm:prefix_cache_hits_total",
    "vllm:mm_cache_queries_total",
    "vllm:mm_cache_hits_total",
)


def make_png(width: int = 96, height: int = 64) -> bytes:
    """A small deterministic RGB gradient PNG, stdlib only."""
    rows = bytearray()
    for y in range(height):
        rows.append(0)  # filter type: none
        for x in range(width):
            rows += bytes(((x * 255) // (width - 1), (y * 255) // (height - 1), 128))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + tag
            + data
            + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)
        )

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(bytes(rows), 9))
        + chunk(b"IEND", b"")
    )


def fail(msg: str) -> None:
    print(f"[smoke] FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def wait_healthy(client: httpx.Client, timeout: float) -> float:
    t0 = time.monotonic()
    last = ""
    while time.monotonic() - t0 < timeout:
        try:
            r = client.get("/health", timeout=2.0)
            if r.status_code == 200:
                return time.monotonic() - t0
            last = f"HTTP {r.status_code}"
        except httpx.HTTPError as e:
            last = type(e).__name__
        time.sleep(0.25)
    fail(f"/health not OK after {timeout:.0f}s (last: {last})")
    raise AssertionError  # unreachable


def read_metrics(client: httpx.Client) -> dict[str, float]:
    r = client.get("/metrics", timeout=10.0)
    r.raise_for_status()
    out: dict[str, float] = {}
    for line in r.text.splitlines():
        if line.startswith("#"):
            continue
        name = line.split("{", 1)[0].split(" ", 1)[0]
        if name in METRICS:
            out[name] = out.get(name, 0.0) + float(line.rsplit(" ", 1)[1])
    return out


def metric_lines(client: httpx.Client) -> list[str]:
    text = client.get("/metrics", timeout=10.0).text
    return [
        ln
        for ln in text.splitlines()
        if not ln.startswith("#") and ln.split("{", 1)[0].split(" ", 1)[0] in METRICS
    ]


def request_body(image_b64: str, stream: bool = False) -> dict[str, Any]:
    body: dict[str, Any] = {
        "model": MODEL,
        "messages": [
            {
                "role": "system",
                "content": "You are a search agent. "
                "Think in <reason>, then act with one <tool_call>.",
            },
            {
                "role": "user",
                "content": [
                    {
                        "type": "image_url",
                        "image_url": {"url": f"data:image/png;base64,{image_b64}"},
                    },
                    {"type": "text", "text": "Which landmark is shown in this picture?"},
                ],
            },
        ],
        "max_tokens": 256,
        "temperature": 0.0,
        "seed": 0,
        "structured_outputs": {"regex": ACTION_REGEX},
        "stop": ["</tool_call>", "</answer>"],
        "include_stop_str_in_output": True,
    }
    if stream:
        body["stream"] = True
        body["stream_options"] = {"include_usage": True}
    return body


def check_action(text: str) -> dict[str, Any]:
    if not re.fullmatch(ACTION_REGEX, text):
        fail(f"output does not match the action grammar: {text!r}")
    m = re.search(r"<tool_call>(.*)</tool_call>", text, re.S)
    assert m is not None
    call: dict[str, Any] = json.loads(m.group(1))
    if call.get("name") != "text_search" or not isinstance(
        call.get("arguments", {}).get("input"), list
    ):
        fail(f"tool call has the wrong shape: {call!r}")
    return call


def chat(client: httpx.Client, body: dict[str, Any]) -> tuple[dict[str, Any], float]:
    t0 = time.monotonic()
    r = client.post("/v1/chat/completions", json=body, timeout=120.0)
    dt = time.monotonic() - t0
    if r.status_code != 200:
        fail(f"chat completion HTTP {r.status_code}: {r.text[:2000]}")
    data: dict[str, Any] = r.json()
    return data, dt


def chat_stream(
    client: httpx.Client, body: dict[str, Any]
) -> tuple[str, dict[str, Any] | None, float, float]:
    t0 = time.monotonic()
    ttft = None
    text = []
    usage = None
    last_chunk: dict[str, Any] | None = None
    with client.stream("POST", "/v1/chat/completions", json=body, timeout=120.0) as r:
        if r.status_code != 200:
            r.read()
            fail(f"streamed chat completion HTTP {r.status_code}: {r.text[:2000]}")
        for line in r.iter_lines():
            if not line.startswith("data: "):
                continue
            data = line[len("data: ") :]
            if data == "[DONE]":
                break
            chunk = json.loads(data)
            last_chunk = chunk
            for ch in chunk.get("choices", []):
                delta = ch.get("delta", {}).get("content")
                if delta:
                    if ttft is None:
                        ttft = time.monotonic() - t0
                    text.append(delta)
            if chunk.get("usage"):
                usage = chunk["usage"]
    if last_chunk is None or not last_chunk.get("usage"):
        fail(f"last streamed chunk carries no usage: {last_chunk!r}")
    return "".join(text), usage, ttft or 0.0, time.monotonic() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description="Smoke-test the tiny Qwen3-VL vLLM server")
    ap.add_argument("--base-url", default="http://127.0.0.1:8011")
    ap.add_argument("--wait", type=float, default=120.0, help="seconds to wait for /health")
    args = ap.parse_args()

    with httpx.Client(base_url=args.base_url) as client:
        waited = wait_healthy(client, args.wait)
        print(f"[smoke] /health OK after {waited:.1f}s of waiting")
        models = [m["id"] for m in client.get("/v1/models", timeout=10.0).json()["data"]]
        if MODEL not in models:
            fail(f"served models {models} lack {MODEL}")
        before = read_metrics(client)

        png = make_png()
        image_b64 = base64.b64encode(png).decode()
        body = request_body(image_b64)

        resp, dt = chat(client, body)
        text = resp["choices"][0]["message"]["content"]
        usage = resp.get("usage")
        finish = resp["choices"][0]["finish_reason"]
        print(f"[smoke] request 1 (plain): {dt * 1000:.0f} ms, finish_reason={finish}")
        print(f"[smoke]   text: {text}")
        print(f"[smoke]   usage: {json.dumps(usage)}")
        call = check_action(text)
        print(f"[smoke]   tool call parsed: {json.dumps(call)}")
        if (
            not usage
            or usage.get("prompt_tokens", 0) <= 0
            or usage.get("completion_tokens", 0) <= 0
        ):
            fail(f"bad usage: {usage!r}")

        resp2, dt2 = chat(client, body)
        text2 = resp2["choices"][0]["message"]["content"]
        print(
            f"[smoke] request 2 (same prompt): {dt2 * 1000:.0f} ms, identical text: {text2 == text}"
        )
        check_action(text2)

        s_text, s_usage, ttft, s_dt = chat_stream(client, request_body(image_b64, stream=True))
        print(
            f"[smoke] request 3 (streamed): ttft {ttft * 1000:.0f} ms, "
            f"total {s_dt * 1000:.0f} ms, identical text: {s_text == text}"
        )
        print(f"[smoke]   usage in last chunk: {json.dumps(s_usage)}")
        check_action(s_text)

        after = read_metrics(client)
        print("[smoke] /metrics lines:")
        for ln in metric_lines(client):
            print(f"[smoke]   {ln}")
        print("[smoke] /metrics change over this run:")
        for name in METRICS:
            if name in after:
                print(f"[smoke]   {name}: +{after[name] - before.get(name, 0.0):g}")
        missing = [n for n in METRICS if n not in after]
        if missing:
            fail(f"/metrics lacks {missing}")
        if (
            after["vllm:prefix_cache_hits_total"] - before.get("vllm:prefix_cache_hits_total", 0.0)
            <= 0
        ):
            fail("repeating the prompt produced no prefix-cache hits")
        if after["vllm:mm_cache_hits_total"] - before.get("vllm:mm_cache_hits_total", 0.0) <= 0:
            fail("repeating the image produced no multimodal-cache hits")
    print("[smoke] OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
