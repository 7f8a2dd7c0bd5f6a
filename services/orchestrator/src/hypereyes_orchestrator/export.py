"""Runs as supervised fine-tuning data: one chat-format JSONL record per run.

A record is `{"id", "messages", "metadata"}`: `messages` is the conversation the policy
saw, in the OpenAI chat format (system prompt; user turns with `image_url` parts as data
URLs and the observation text; assistant turns exactly as generated, tags included), so
SFT tools that read OpenAI-style messages (TRL, LLaMA-Factory, ms-swift) take it as is;
`metadata` says how the run ended, so a dataset can keep only completed runs.
"""

import asyncio
from typing import Any

from hypereyes.imagestore import ImageStore
from hypereyes.redis_client import RedisClient
from hypereyes_api.runs import RunResult
from hypereyes_orchestrator.conversation import conversation, restore
from hypereyes_orchestrator.store import RunStore


class ExportError(Exception):
    """A run that can't be exported, and why."""


def sft_record(run_id: str, messages: list[dict[str, Any]], result: RunResult) -> dict[str, Any]:
    return {
        "id": run_id,
        "messages": [_openai(message) for message in messages],
        "metadata": result.model_dump(
            mode="json", include={"status", "answer", "usage", "tool_rounds", "tool_invocations"}
        ),
    }


async def export_run(redis: RedisClient, run_id: str) -> dict[str, Any]:
    """The SFT record of a finished run, rebuilt from its final state and stored images."""
    state, result = await RunStore(redis).final(run_id)
    if result is None:
        raise ExportError(f"{run_id}: no such finished run (unknown, running or expired)")
    if state is None:
        raise ExportError(f"{run_id}: the run ended before its first turn")
    store = ImageStore(redis, ttl_s=1)
    images = []
    for sha in state.images:
        data = await store.get(sha)
        if data is None:
            raise ExportError(f"{run_id}: an input image has expired from the image store")
        images.append(data)
    parts = await asyncio.to_thread(restore, state, images)
    messages = conversation(state, parts)
    return sft_record(run_id, messages, result)


def _openai(message: dict[str, Any]) -> dict[str, Any]:
    """Drop the vLLM-only `uuid` of image parts: plain OpenAI chat format."""
    content = message["content"]
    if isinstance(content, str):
        return message
    parts = [{k: v for k, v in part.items() if k != "uuid"} for part in content]
    return {**message, "content": parts}
