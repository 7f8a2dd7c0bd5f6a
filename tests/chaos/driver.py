"""The campaign's clients: each ask is one client, at its own time, by its own API — a
sync `/v1/ask`, an SSE `/v1/ask` followed to the end, or an OpenAI chat completion — that
behaves as a careful user's code: a refused ask (429, 503) is sent again after its
`Retry-After`, a gateway gone is left for the other, a stream cut off is resumed on the
other gateway with `Last-Event-ID`. Every attempt is recorded for the checker.

Each attempt's question carries a tag (`[chaos 0042/1]`: ask 42, attempt 1), so the run an
attempt made is found in Redis, and in policy-sim's log, by its question alone."""

import asyncio
import json
import random
import re
import time
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import httpx
import openai

from loadtests.mosaics import build
from tests.chaos.stack import API_KEY
from tests.sse import frames

ClientKind = Literal["sync", "sse", "chat"]
KIND_WEIGHTS: dict[ClientKind, float] = {"sync": 0.35, "sse": 0.4, "chat": 0.25}
TEXT_ONLY_SHARE = 0.1
TEXT_QUESTIONS = (
    "Who was the first woman to command a Space Shuttle mission?",
    "Which programming language did Grace Hopper help create?",
    "When was the Eiffel Tower built?",
)
TAG = re.compile(r"\[chaos (\d{4})/(\d+)\]")
MAX_ATTEMPTS = 10
"""With backoff doubling from BACKOFF_S to 4 s: a client rides out about 25 s with no
gateway answering (both replicas down at once, as when their restarts overlap)."""
BACKOFF_S = 0.25
MAX_RESUMES = 30
RUN_TIMEOUT_S = 240.0
HTTP_TIMEOUT = httpx.Timeout(RUN_TIMEOUT_S + 30, connect=3.0)
TRANSIENT = (httpx.TransportError, openai.APIConnectionError)


def tag(ask: int, attempt: int) -> str:
    return f"[chaos {ask:04d}/{attempt}]"


@dataclass(frozen=True)
class Ask:
    number: int
    at_s: float
    kind: ClientKind
    question: str
    image_b64: str | None


@dataclass
class Attempt:
    tag: str
    gateway: int
    at_s: float = 0.0
    """When it began, from the campaign's start."""
    number: int = 0
    run_id: str | None = None
    http_status: int | None = None
    outcome: str = ""
    """`answered` (the run's end reached this client), else why the attempt ended."""
    status: str | None = None
    """The run's final status as this client was told it."""
    answer: str | None = None
    events: list[str] = field(default_factory=list)
    """The ids of the run's events this client received, in order, over every stream."""
    resumes: int = 0
    retry_after_missing: bool = False
    """A 429 or 503 without `Retry-After`."""


@dataclass
class Client:
    ask: Ask
    attempts: list[Attempt] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def answered(self) -> Attempt | None:
        return next((a for a in self.attempts if a.outcome == "answered"), None)


def plan_asks(rng: random.Random, runs: int, window_s: float, images: Path) -> list[Ask]:
    manifest = build(images, count=max(16, runs), seed=rng.randrange(1 << 16))
    entries = [json.loads(line) for line in manifest.read_text().splitlines() if line]
    kinds, weights = zip(*KIND_WEIGHTS.items(), strict=True)
    asks = []
    for number in range(runs):
        at = round(rng.uniform(0, window_s * 0.9), 2)
        kind = rng.choices(kinds, weights)[0]
        if rng.random() < TEXT_ONLY_SHARE:
            asks.append(Ask(number, at, kind, rng.choice(TEXT_QUESTIONS), None))
            continue
        entry = entries[rng.randrange(len(entries))]
        asks.append(Ask(number, at, kind, entry["question"], entry["b64"]))
    return sorted(asks, key=lambda a: a.at_s)


class Driver:
    def __init__(self, gateways: list[str], started: float) -> None:
        self._gateways = gateways
        self._started = started
        self._http = httpx.AsyncClient(
            timeout=HTTP_TIMEOUT,
            headers={"Authorization": f"Bearer {API_KEY}"},
            limits=httpx.Limits(max_connections=None, max_keepalive_connections=50),
        )
        self._chat = [
            openai.AsyncOpenAI(
                base_url=f"{url}/v1", api_key=API_KEY, max_retries=0, timeout=RUN_TIMEOUT_S + 30
            )
            for url in gateways
        ]

    async def aclose(self) -> None:
        await self._http.aclose()
        for chat in self._chat:
            await chat.close()

    async def run(self, asks: list[Ask], *, deadline_s: float) -> list[Client]:
        """Every ask's client, as far as it got by `deadline_s` after the start: a client
        still waiting then is one the system left hanging."""
        clients = [Client(ask) for ask in asks]
        tasks = [asyncio.create_task(self._client(client)) for client in clients]
        left = self._started + deadline_s - time.monotonic()
        _, pending = await asyncio.wait(tasks, timeout=max(0.0, left))
        for task in pending:
            task.cancel()
        await asyncio.gather(*pending, return_exceptions=True)
        for client, task in zip(clients, tasks, strict=True):
            if task in pending and client.attempts:
                client.attempts[-1].outcome = "still waiting at the campaign's deadline"
        return clients

    async def _client(self, client: Client) -> None:
        ask = client.ask
        await asyncio.sleep(max(0.0, self._started + ask.at_s - time.monotonic()))
        began = time.monotonic()
        for number in range(MAX_ATTEMPTS):
            gateway = (ask.number + number) % len(self._gateways)
            at_s = time.monotonic() - self._started
            attempt = Attempt(tag(ask.number, number), gateway, at_s, number)
            client.attempts.append(attempt)
            wait_s = await self._attempt(ask, attempt)
            if wait_s is None:
                break
            await asyncio.sleep(wait_s)
        client.seconds = time.monotonic() - began

    def _question(self, ask: Ask, attempt: Attempt) -> str:
        return f"{ask.question} {attempt.tag}"

    async def _attempt(self, ask: Ask, attempt: Attempt) -> float | None:
        """One try; None when the client is done, else how long to wait for the next."""
        try:
            match ask.kind:
                case "sync":
                    return await self._sync(ask, attempt)
                case "sse":
                    return await self._sse(ask, attempt)
                case "chat":
                    return await self._chat_completion(ask, attempt)
        except TRANSIENT as exc:
            attempt.outcome = f"connection: {type(exc).__name__}"
            if attempt.run_id is not None and ask.kind == "sse":
                return await self._resume(attempt)
            return min(BACKOFF_S * 2.0**attempt.number, 4.0)

    def _body(self, ask: Ask, attempt: Attempt, *, stream: bool) -> dict[str, object]:
        images = [{"data": ask.image_b64}] if ask.image_b64 else []
        options = {"stream": stream, "timeout_s": RUN_TIMEOUT_S}
        return {"question": self._question(ask, attempt), "images": images, "options": options}

    def _refused(self, attempt: Attempt, status: int, headers: Mapping[str, str]) -> float | None:
        """The wait before trying again after a refusal; None when it is final."""
        attempt.http_status = status
        attempt.outcome = f"refused {status}"
        if status in (429, 503):
            after = headers.get("retry-after")
            attempt.retry_after_missing = after is None
            return min(float(after or 1), 5.0)
        if status == 500:
            return 0.5  # counted against the goal: tried again
        return None  # final: a 502 for a run that failed, a 4xx for a bad ask

    async def _sync(self, ask: Ask, attempt: Attempt) -> float | None:
        url = f"{self._gateways[attempt.gateway]}/v1/ask"
        response = await self._http.post(url, json=self._body(ask, attempt, stream=False))
        if response.status_code != 200:
            return self._refused(attempt, response.status_code, response.headers)
        body = response.json()
        attempt.http_status, attempt.run_id = 200, body["id"]
        attempt.outcome, attempt.status, attempt.answer = (
            "answered",
            body["status"],
            body.get("answer"),
        )
        return None

    async def _chat_completion(self, ask: Ask, attempt: Attempt) -> float | None:
        content: list[dict[str, object]] = [{"type": "text", "text": self._question(ask, attempt)}]
        if ask.image_b64:
            url = f"data:image/jpeg;base64,{ask.image_b64}"
            content.insert(0, {"type": "image_url", "image_url": {"url": url}})
        try:
            completion = await self._chat[attempt.gateway].chat.completions.create(
                model="hypereyes",
                messages=[{"role": "user", "content": content}],  # type: ignore[list-item,misc]
            )
        except openai.APIStatusError as exc:
            return self._refused(attempt, exc.status_code, exc.response.headers)
        attempt.http_status = 200
        attempt.run_id = "run_" + completion.id.removeprefix("chatcmpl-")
        attempt.outcome, attempt.status = (
            "answered",
            _chat_status(completion.choices[0].finish_reason),
        )
        attempt.answer = completion.choices[0].message.content
        return None

    async def _sse(self, ask: Ask, attempt: Attempt) -> float | None:
        url = f"{self._gateways[attempt.gateway]}/v1/ask"
        body = self._body(ask, attempt, stream=True)
        async with self._http.stream("POST", url, json=body) as response:
            if response.status_code != 200:
                await response.aread()
                return self._refused(attempt, response.status_code, response.headers)
            attempt.http_status = 200
            if await self._follow(attempt, frames(response)):
                return None
        return await self._resume(attempt)

    async def _resume(self, attempt: Attempt) -> float | None:
        """Follow the run on, from the last event received, on the other gateway."""
        while attempt.resumes < MAX_RESUMES:
            attempt.resumes += 1
            attempt.gateway = (attempt.gateway + 1) % len(self._gateways)
            url = f"{self._gateways[attempt.gateway]}/v1/runs/{attempt.run_id}/events"
            headers = {"Last-Event-ID": attempt.events[-1]} if attempt.events else {}
            try:
                async with self._http.stream("GET", url, headers=headers) as response:
                    if response.status_code != 200:
                        await response.aread()
                        attempt.outcome = f"resume refused {response.status_code}"
                        if response.status_code not in (429, 503) and response.status_code < 500:
                            return None  # the run is gone (404): the checker counts it
                    elif await self._follow(attempt, frames(response)):
                        return None
            except httpx.TransportError as exc:
                attempt.outcome = f"connection: {type(exc).__name__}"
            await asyncio.sleep(0.3)
        return None

    async def _follow(self, attempt: Attempt, frames: AsyncIterator[tuple[str, str, str]]) -> bool:
        """Read frames into the attempt; True once the run's end arrived."""
        async for event, event_id, data in frames:
            if event == "run.queued":
                attempt.run_id = json.loads(data)["id"]
            elif event == "stream.error":
                attempt.outcome = "stream.error"
                return False
            if event_id:
                attempt.events.append(event_id)
            if event == "run.finished":
                finished = json.loads(data)
                attempt.outcome, attempt.status = "answered", finished["status"]
                attempt.answer = finished.get("answer")
                return True
        attempt.outcome = "stream ended early"
        return False


def _chat_status(finish_reason: str | None) -> str:
    return "completed" if finish_reason == "stop" else f"finish_reason {finish_reason}"
