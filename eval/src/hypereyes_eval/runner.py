"""Asking a benchmark: every item through `POST /v1/ask`, `concurrency` at once.

A refusal for load (429, 503) waits its `Retry-After` and asks again, within the item's
own deadline; each finished item is judged and appended to the results file at once, so
an interrupted evaluation keeps what it did and a second one with the same file asks
only what is left (and what failed for a reason that may pass: a timeout, an unreachable
or failing server).
"""

import asyncio
import base64
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import httpx
from pydantic import ValidationError

from hypereyes.errors import error_message
from hypereyes_api.v1 import AskOptions, AskRequest, AskResponse, ImageInput
from hypereyes_eval import records
from hypereyes_eval.bench import Bench, Item
from hypereyes_eval.judges import Judge, JudgeUnavailable
from hypereyes_eval.records import ErrorKind, Judgement, Record
from hypereyes_search.api import CacheControl

BudgetName = Literal["paper-eval", "training"]
BUDGETS: dict[BudgetName, tuple[int, int]] = {"paper-eval": (19, 18), "training": (9, 8)}
"""(max_turns, max_tool_calls): the paper evaluates with 18 tool calls in 19 turns and
trains with 8 in 9."""

RETRY_AFTER_MAX_S = 60.0
HTTP_GRACE_S = 30.0
"""Beyond the run's own timeout: the gateway's queue grace and the answer's way back."""


class EvaluationError(Exception):
    """What stops a whole evaluation, not one item: the gateway can't be reached at the
    start, or it refuses the API key (every item would fail the same way)."""


@dataclass(frozen=True)
class Target:
    base_url: str
    api_key: str
    concurrency: int = 8
    timeout_s: float = 600.0
    """Per item: queue, run, retries and all."""


def ask_options(
    budget: BudgetName,
    *,
    max_turns: int | None = None,
    max_tool_calls: int | None = None,
    temperature: float = 0.0,
    seed: int | None = None,
    timeout_s: float = 600.0,
    cache: CacheControl | None = None,
) -> AskOptions:
    turns, calls = BUDGETS[budget]
    return AskOptions(
        max_turns=max_turns or turns,
        max_tool_calls=calls if max_tool_calls is None else max_tool_calls,
        temperature=temperature,
        seed=seed,
        search_cache=cache,
        include_trajectory=True,
        timeout_s=timeout_s,
    )


def options_record(options: AskOptions) -> dict[str, Any]:
    """What a results file says its items were asked with."""
    return options.model_dump(mode="json", exclude_none=True, exclude={"stream"})


@dataclass
class Tally:
    """What the progress line shows as the evaluation goes."""

    done: int = 0
    correct: int = 0
    failed: int = 0
    tokens: int = 0
    rounds: int = 0
    ran: int = 0
    retries: int = 0

    def add(self, record: Record) -> None:
        self.done += 1
        self.correct += record.correct
        self.failed += record.status != "completed"
        self.retries += record.asks - 1
        if record.usage is not None:
            self.ran += 1
            self.tokens += record.usage.total_tokens
            self.rounds += record.tool_rounds or 0

    def line(self) -> str:
        if not self.done:
            return ""
        cost = (
            f" · {self.tokens / self.ran / 1000:.1f}k tok · t_c {self.rounds / self.ran:.2f}"
            if self.ran
            else ""
        )
        retried = f" · {self.retries} retried" if self.retries else ""
        return f"acc {self.correct / self.done:.1%}{cost} · {self.failed} failed{retried}"


class Evaluation:
    def __init__(
        self,
        bench: Bench,
        target: Target,
        options: AskOptions,
        judge: Judge,
        out: Path,
    ) -> None:
        self.bench = bench
        self.target = target
        self.options = options
        self.judge = judge
        self.out = out
        self.asked = options_record(options)
        """What every record says it was asked with."""
        self.tally = Tally()
        self.on_record: Callable[[Record, Tally], None] | None = None
        """Told of each record as it is written (a progress bar)."""

    def pending(self) -> list[Item]:
        """The items still to ask; refuses a results file asked with other options."""
        earlier = records.read(self.out)
        if earlier and earlier[0].options != self.asked:
            raise records.ResultsError(
                f"{self.out} holds results asked with other options "
                f"({earlier[0].options}); use another --out, or the same options"
            )
        done = {r.id for r in earlier if r.done}
        return [item for item in self.bench.items if item.id not in done]

    async def run(self, items: list[Item]) -> None:
        queue: asyncio.Queue[Item] = asyncio.Queue()
        for item in items:
            queue.put_nowait(item)
        appender = records.Appender(self.out)
        limits = httpx.Limits(max_connections=self.target.concurrency)
        headers = {"Authorization": f"Bearer {self.target.api_key}"}
        try:
            async with (
                httpx.AsyncClient(
                    base_url=self.target.base_url, headers=headers, limits=limits
                ) as http,
                asyncio.TaskGroup() as workers,
            ):
                await _reachable(http, self.target.base_url)
                for _ in range(min(self.target.concurrency, len(items))):
                    workers.create_task(self._work(http, queue, appender))
        except* EvaluationError as stopped:
            raise stopped.exceptions[0] from None
        finally:
            appender.close()

    async def _work(
        self, http: httpx.AsyncClient, queue: "asyncio.Queue[Item]", appender: records.Appender
    ) -> None:
        while not queue.empty():
            item = queue.get_nowait()
            record = await self._ask(http, item)
            try:
                record.judgement = await judge_record(self.judge, record)
            except JudgeUnavailable as exc:  # kept undecided: `hypereyes eval judge` later
                record.judgement = Judgement(judge=self.judge.name, correct=None, error=str(exc))
            appender.write(record)
            self.tally.add(record)
            if self.on_record is not None:
                self.on_record(record, self.tally)

    async def _ask(self, http: httpx.AsyncClient, item: Item) -> Record:
        record = Record(
            id=item.id,
            bench=self.bench.name,
            question=item.question,
            answers=item.answers,
            category=item.category,
            options=self.asked,
            status="error",
            asks=0,
        )
        try:
            images = [_image(self.bench.root, image) for image in item.images]
        except OSError as exc:
            return _failed(record, "image", f"an image can't be read: {exc}")
        body = AskRequest(question=item.question, images=images, options=self.options)
        payload = body.model_dump(mode="json", exclude_none=True)
        deadline = time.monotonic() + self.target.timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return _failed(record, "timeout", "no answer within the item's timeout")
            record.asks += 1
            try:
                response = await http.post(
                    "/v1/ask", json=payload, timeout=httpx.Timeout(left + HTTP_GRACE_S)
                )
            except httpx.TimeoutException:
                return _failed(record, "timeout", "no answer within the item's timeout")
            except httpx.TransportError as exc:
                return _failed(record, "unreachable", f"the gateway can't be reached: {exc!r}")
            if response.status_code in (429, 503) and "retry-after" in response.headers:
                await asyncio.sleep(min(_retry_after(response), left, RETRY_AFTER_MAX_S))
                continue
            return _answered(record, response)


async def _reachable(http: httpx.AsyncClient, url: str) -> None:
    try:
        response = await http.get("/healthz", timeout=10)
    except httpx.TransportError as exc:
        raise EvaluationError(f"the gateway at {url} can't be reached ({exc!r})") from None
    if response.status_code != 200:
        raise EvaluationError(f"the gateway at {url} is not healthy: {_message(response)}")


def _image(root: Path, image: str | bytes) -> ImageInput:
    if isinstance(image, bytes):
        return ImageInput(data=base64.b64encode(image).decode())
    if image.startswith(("http://", "https://", "data:")):
        return ImageInput(url=image) if image.startswith("http") else ImageInput(data=image)
    data = (root / image).read_bytes()
    return ImageInput(data=base64.b64encode(data).decode())


def _retry_after(response: httpx.Response) -> float:
    try:
        return max(0.0, float(response.headers["retry-after"]))
    except ValueError:
        return 1.0


def _failed(record: Record, kind: ErrorKind, message: str, status: int | None = None) -> Record:
    record.status, record.error_kind = "error", kind
    record.error, record.http_status = message, status
    return record


def _answered(record: Record, response: httpx.Response) -> Record:
    status = response.status_code
    if status == 401:
        raise EvaluationError(f"the gateway refused the API key ({_message(response)})")
    if status != 200:
        kind: ErrorKind = "server" if status >= 500 or status == 429 else "refused"
        if status == 504:
            kind = "timeout"
        return _failed(record, kind, _message(response), status)
    try:
        answer = AskResponse.model_validate_json(response.content)
    except ValidationError as exc:
        return _failed(record, "server", f"the gateway's answer is not an AskResponse: {exc}", 200)
    record.http_status = 200
    record.status = answer.status if answer.status not in ("queued", "running") else "error"
    record.run_id, record.answer, record.error = answer.id, answer.answer, answer.error
    record.usage, record.latency_ms = answer.usage, answer.latency_ms
    record.tool_rounds, record.tool_invocations = answer.tool_rounds, answer.tool_invocations
    record.trajectory = answer.trajectory
    return record


def _message(response: httpx.Response) -> str:
    return f"HTTP {response.status_code}: {error_message(response.content)}"


async def judge_record(judge: Judge, record: Record) -> Judgement:
    if not record.answer:
        why = record.error or f"the run ended {record.status}"
        return Judgement(judge=judge.name, correct=False, error=f"no answer to judge: {why}")
    return await judge.judge(record.question, record.answer, record.answers)


async def rejudge(
    judge: Judge,
    results: list[Record],
    *,
    concurrency: int,
    on_record: Callable[[Record], None] | None = None,
) -> None:
    """Judge every record again, in place, `concurrency` at once. A judge that can't be
    asked stops it (`EvaluationError`): the caller leaves the file as it was."""
    gate = asyncio.Semaphore(concurrency)

    async def one(record: Record) -> None:
        async with gate:
            record.judgement = await judge_record(judge, record)
        if on_record is not None:
            on_record(record)

    try:
        async with asyncio.TaskGroup() as group:
            for record in results:
                group.create_task(one(record))
    except* JudgeUnavailable as failed:
        raise EvaluationError(str(failed.exceptions[0])) from None
