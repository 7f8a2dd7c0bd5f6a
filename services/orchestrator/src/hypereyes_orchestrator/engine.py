"""The HyperEyes ReAct loop: policy turn → parsed action → one parallel tool round →
observation, until an answer, a budget, a deadline or a cancellation ends the run.

Messages are append-only, so vLLM's prefix cache is reused turn after turn. Budgets are
PROTOCOL.md's: the observation carries the "1 call left" and "no calls left" hints, a
malformed turn gets one repair message (a second one fails the run), and a tool call made
with no calls left ends the run as `budget_exhausted`.

A run is resumable: after every turn its `RunState` goes to `RunHooks.checkpoint`, and
`Engine.resume` goes on from such a state with the next turn.
"""

import asyncio
import contextlib
import logging
import time
from collections.abc import Coroutine, Sequence
from typing import Any, Protocol

from opentelemetry import trace

from hypereyes.images import ImageError, content_hash
from hypereyes.protocol import observations as obs
from hypereyes.protocol.actions import ToolCall, Turn, parse_turn
from hypereyes_api import events
from hypereyes_api.runs import Latency, RunOptions, RunResult, RunStatus, TurnRecord
from hypereyes_orchestrator import metrics
from hypereyes_orchestrator.conversation import Parts, after_turn, conversation, restore
from hypereyes_orchestrator.policy import Completion, PolicyError, PolicyUnavailable
from hypereyes_orchestrator.state import RunState
from hypereyes_orchestrator.tools import Round, run_round
from hypereyes_orchestrator.transcript import Transcript
from hypereyes_search.client import SearchClient

DECODES_AT_ONCE = 2
CONTEXT_RESERVE = 4096
"""Tokens kept free for one observation: 3 crops of the 1,200-token budget and the text."""
_tracer = trace.get_tracer(__name__)
log = logging.getLogger(__name__)


class RunAbandoned(Exception):
    """Raised by hooks when the run is no longer this process's to finish: the engine
    stops at once, with no result."""


class Policy(Protocol):
    """What the engine needs of a policy: one turn of the conversation (`PolicyClient`
    speaks to vLLM or policy-sim; tests may bring their own)."""

    def transcript(self, messages: list[dict[str, Any]]) -> Transcript: ...

    async def complete(
        self, transcript: Transcript, options: RunOptions, *, last: bool = False
    ) -> Completion: ...


class RunHooks:
    """What a hosted run does at each step. The defaults do nothing: an in-process run."""

    async def event(self, event: events.Event) -> None:
        return None

    async def checkpoint(self, state: RunState) -> None:
        return None


class _Run:
    """A run in memory: its state and what is rebuilt from it."""

    def __init__(self, state: RunState, hooks: RunHooks, cancel: asyncio.Event) -> None:
        self.state = state
        self.hooks = hooks
        self.cancel = cancel
        self.profile = obs.PROFILES[state.options.profile]
        self.parts: Parts = {}
        self.messages: list[dict[str, Any]] = []
        self.transcript: Transcript  # with the messages, once restored
        self.began = time.monotonic()
        self.status: RunStatus = "budget_exhausted"
        self.answer: str | None = None
        self.error: str | None = None
        self.unfinished: TurnRecord | None = None
        """The policy's turn whose tool round has not ended: kept in the result of a run
        that ends during it (a timeout, a cancel), since its tokens and round counted."""

    def elapsed(self) -> float:
        return self.state.elapsed_s + time.monotonic() - self.began


class Engine:
    def __init__(self, policy: Policy, search: SearchClient) -> None:
        self._policy = policy
        self._search = search
        # Decoding a run's inputs holds them whole (120 MB for a 40 M-pixel image) until
        # they are cut down: however many runs start at once, two decode at a time.
        self._decoding = asyncio.Semaphore(DECODES_AT_ONCE)

    async def run(
        self,
        question: str,
        images: Sequence[bytes],
        options: RunOptions | None = None,
        *,
        hooks: RunHooks | None = None,
        cancel: asyncio.Event | None = None,
    ) -> RunResult:
        """One run from the start, in this process (`hooks` see its events)."""
        state = RunState(
            question=question,
            images=[content_hash(data) for data in images],
            options=options or RunOptions(),
        )
        return await self.resume(state, images, hooks=hooks, cancel=cancel)

    async def resume(
        self,
        state: RunState,
        images: Sequence[bytes],
        *,
        hooks: RunHooks | None = None,
        cancel: asyncio.Event | None = None,
    ) -> RunResult:
        """Go on from `state` (a fresh one starts at the first turn) to the run's end.

        `images` are the input images' bytes; setting `cancel` stops the run at once, and
        the time already spent counts against the run's deadline.
        """
        run = _Run(state, hooks or RunHooks(), cancel or asyncio.Event())
        metrics.ACTIVE.inc()
        with _tracer.start_as_current_span(
            "invoke_agent hypereyes", attributes={"gen_ai.operation.name": "invoke_agent"}
        ) as span:
            try:
                async with asyncio.timeout(max(0.0, state.options.timeout_s - state.elapsed_s)):
                    await self._restore(run, images)
                    await self._until_cancelled(run, self._loop(run))
            except TimeoutError:
                run.status = "timeout"
                run.error = f"the run took over {state.options.timeout_s:g} s"
            except (PolicyError, PolicyUnavailable) as exc:
                run.status, run.error = "failed", str(exc)
            except ImageError as exc:
                run.status, run.error = "failed", f"an input image can't be used: {exc}"
            except RunAbandoned:
                raise
            except Exception as exc:  # a bug: the run fails, its trajectory stands
                log.exception("run failed unexpectedly")
                run.status, run.error = "failed", f"internal error ({type(exc).__name__})"
            finally:
                metrics.ACTIVE.dec()
            span.set_attribute("hypereyes.status", run.status)
            span.set_attribute("hypereyes.tool_rounds", state.tool_rounds)
        match run.status:
            case "failed" | "timeout" as status:
                await run.hooks.event(events.RunError(status=status, message=run.error or status))
        if run.unfinished is not None:
            state.trajectory.append(run.unfinished)
        return self._result(run)

    async def _restore(self, run: _Run, images: Sequence[bytes]) -> None:
        """Decode the inputs, recut the crops and rebuild the conversation so far."""
        state, registry = run.state, run.state.registry
        if registry.issued == 0:  # a fresh run: the inputs are img_0…
            registry.issued = registry.attached = len(images)
        async with self._decoding:
            run.parts = await asyncio.to_thread(restore, state, images)
        run.messages = conversation(state, run.parts)
        run.transcript = self._policy.transcript(run.messages)

    @staticmethod
    async def _until_cancelled(run: _Run, loop: Coroutine[Any, Any, None]) -> None:
        """Run the loop until it ends or `run.cancel` is set, whichever comes first."""
        work = asyncio.ensure_future(loop)
        # Its exception is read whatever ends this task: raised below, or dropped when this
        # task was cancelled just as the loop failed (a worker that lost the run, woken
        # from a pause) — never left for asyncio's "Task exception was never retrieved".
        work.add_done_callback(_read_exception)
        stop = asyncio.ensure_future(run.cancel.wait())
        try:
            await asyncio.wait({work, stop}, return_when=asyncio.FIRST_COMPLETED)
        finally:  # also when this task is cancelled itself (a deadline, a shutdown)
            stop.cancel()
            if not work.done():
                work.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await work
        if work.cancelled():
            run.status, run.error = "cancelled", "cancelled by the client"
            return
        work.result()

    async def _loop(self, run: _Run) -> None:
        state, options = run.state, run.state.options
        for index in range(len(state.trajectory), options.max_turns):
            await run.hooks.event(events.TurnStarted(turn=index))
            record, turn = await self._turn(run, index)
            run.unfinished = record
            if turn.kind == "answer":
                run.status, run.answer = "completed", turn.answer
                _keep(run, record)
                await run.hooks.event(events.Answer(turn=index, answer=turn.answer or ""))
                return
            if turn.kind == "malformed":
                if state.repaired:
                    run.status = "failed"
                    run.error = "two malformed turns: " + "; ".join(turn.problems)
                    _keep(run, record)
                    return
                state.repaired = True
                record.observation = obs.repair(run.profile, turn.problems)
            else:
                if not _calls_allowed(state, index):
                    run.error = "the policy called a tool with no tool calls left"
                    _keep(run, record)
                    return
                await self._tool_round(run, turn.tool_calls, record, index)
            _keep(run, record)
            state.elapsed_s = run.elapsed()
            run.began = time.monotonic()
            await run.hooks.checkpoint(state)
        run.error = f"no answer within {options.max_turns} turns"

    async def _turn(self, run: _Run, index: int) -> tuple[TurnRecord, Turn]:
        """One policy call, parsed; its time counts as policy time even if interrupted."""
        state = run.state
        asked = time.monotonic()
        try:
            completion = await self._policy.complete(
                run.transcript, state.options, last=not _calls_allowed(state, index)
            )
        finally:
            policy_s = time.monotonic() - asked
            state.policy_s += policy_s
        metrics.POLICY_LATENCY.observe(policy_s)
        state.usage.prompt_tokens += completion.prompt_tokens
        state.usage.completion_tokens += completion.completion_tokens
        state.context_tokens = completion.prompt_tokens + completion.completion_tokens
        turn = parse_turn(completion.text)
        record = TurnRecord(
            index=index,
            raw=completion.text,
            kind=turn.kind,
            problems=list(turn.problems),
            prompt_tokens=completion.prompt_tokens,
            completion_tokens=completion.completion_tokens,
            cached_prompt_tokens=completion.cached_tokens,
            finish_reason=completion.finish_reason,
            policy_ms=round(policy_s * 1000, 3),
        )
        await run.hooks.event(_model_output(index, completion, turn))
        return record, turn

    async def _tool_round(
        self, run: _Run, calls: Sequence[ToolCall], record: TurnRecord, index: int
    ) -> None:
        state, options = run.state, run.state.options
        state.tool_rounds += 1

        async def started(planned: list[events.ToolStarted]) -> None:
            for event in planned:
                await run.hooks.event(event)

        began = time.monotonic()
        try:
            done: Round = await run_round(
                calls,
                state.registry,
                self._search,
                turn=index,
                profile=run.profile,
                top_k=options.top_k,
                max_images=options.max_images,
                started=started,
                cache=options.search_cache,
            )
        finally:  # an interrupted round's time is tool time too
            tools_s = time.monotonic() - began
            state.tools_s += tools_s
        metrics.TOOL_LATENCY.observe(tools_s)
        state.invocations += done.invocations
        record.tools, record.tools_ms = done.tools, round(tools_s * 1000, 3)
        run.parts.update(done.attachments)
        calls_left = min(options.max_tool_calls - state.tool_rounds, options.max_turns - index - 2)
        # Room for this observation (estimated from what the round adds) and one more turn?
        if state.context_tokens + CONTEXT_RESERVE + options.max_tokens_per_turn > (
            options.max_context_tokens
        ):
            state.out_of_context, calls_left = True, 0
        if len(calls) == 1 and calls[0].name not in ("image_search", "text_search"):
            text = done.content  # PROTOCOL.md: an unknown tool's error has no wrapper
        else:
            text = obs.tool_response(
                run.profile, done.content, question=state.question, calls_left=calls_left
            )
        record.observation, record.attached = text, list(done.attachments)
        for number, (tool, outcomes) in enumerate(zip(done.tools, done.outcomes, strict=True)):
            await run.hooks.event(
                events.ToolFinished(
                    turn=index,
                    call=number,
                    name=tool.name,
                    searches=outcomes,
                    content=tool.content,
                    ms=record.tools_ms,
                )
            )

    @staticmethod
    def _result(run: _Run) -> RunResult:
        return result_of(
            run.state,
            run.status,
            answer=run.answer,
            error=run.error,
            run_s=run.elapsed(),
            messages=run.messages,
        )


def _read_exception(task: "asyncio.Future[None]") -> None:
    if not task.cancelled():
        task.exception()


def _model_output(index: int, completion: Completion, turn: Turn) -> events.ModelOutput:
    return events.ModelOutput(
        turn=index,
        text=completion.text,
        kind=turn.kind,
        reason=turn.reason,
        tool_calls=[events.ToolCall(name=c.name, arguments=c.arguments) for c in turn.tool_calls],
        answer=turn.answer,
        problems=list(turn.problems),
        finish_reason=completion.finish_reason,
        prompt_tokens=completion.prompt_tokens,
        completion_tokens=completion.completion_tokens,
        cached_prompt_tokens=completion.cached_tokens,
    )


def _calls_allowed(state: RunState, index: int) -> bool:
    """Whether turn `index` may still call a tool (else it must answer)."""
    options = state.options
    last_turn = index >= options.max_turns - 1
    return state.tool_rounds < options.max_tool_calls and not last_turn and not state.out_of_context


def _keep(run: _Run, record: TurnRecord) -> None:
    run.unfinished = None
    run.state.trajectory.append(record)
    run.messages.extend(after_turn(record, run.parts))


def result_of(
    state: RunState,
    status: RunStatus,
    *,
    answer: str | None = None,
    error: str | None = None,
    run_s: float | None = None,
    messages: list[dict[str, Any]] | None = None,
) -> RunResult:
    """The result of the run in `state`, ended with `status`; counted in the run metrics."""
    run_s = state.elapsed_s if run_s is None else run_s
    metrics.RUNS.labels(status).inc()
    metrics.TOOL_ROUNDS.observe(state.tool_rounds)
    metrics.TOOL_INVOCATIONS.observe(state.invocations)
    metrics.PROMPT_TOKENS.observe(state.usage.prompt_tokens)
    metrics.COMPLETION_TOKENS.observe(state.usage.completion_tokens)
    metrics.RUN_DURATION.observe(run_s)
    overhead_s = max(0.0, run_s - state.policy_s - state.tools_s)
    return RunResult(
        status=status,
        answer=answer,
        error=error,
        usage=state.usage,
        tool_rounds=state.tool_rounds,
        tool_invocations=state.invocations,
        images=state.registry.attached,
        latency_ms=Latency(
            total_ms=round((state.queue_s + run_s) * 1000, 3),
            queue_ms=round(state.queue_s * 1000, 3),
            policy_ms=round(state.policy_s * 1000, 3),
            tools_ms=round(state.tools_s * 1000, 3),
            overhead_ms=round(overhead_s * 1000, 3),
        ),
        trajectory=state.trajectory,
        messages=messages or [],
    )
