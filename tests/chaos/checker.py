"""The history checker: what the clients recorded, what Redis holds of every run, what
policy-sim says it answered and what the fake SerpAPI saw, held against the promise — an
accepted run is never lost, never runs a turn twice into its history, and every client
that follows it sees every event exactly once, in order.

`read_runs` gathers the store's side; `check` is pure (the unit tests feed it histories
with each kind of fault in them) and returns a `Report` whose `table()` is printed."""

import json
import re
import statistics
from collections import Counter, defaultdict
from dataclasses import dataclass, field

from hypereyes.redis_client import RedisClient
from hypereyes_api.runs import RunInfo
from hypereyes_harness.faults import SEARCH_CAP
from hypereyes_orchestrator.store import SUBMIT_INTERRUPTED, RunStore, events_key, run_id_of
from hypereyes_policy_sim.requestlog import Answered, digest
from tests.chaos.driver import TAG, Attempt, Client


@dataclass(frozen=True)
class StoredRun:
    info: RunInfo
    events: list[tuple[str, str]]
    """The run's event stream in Redis: (id, type), in order."""
    starts: list[str] = field(default_factory=list)
    """Each `run.started`: when (since the run was created), on which worker, from which
    turn: the story of a run that was taken over."""

    @property
    def tag(self) -> str | None:
        match = TAG.search(self.info.request.question)
        return match.group(0) if match else None


async def run_ids(redis: RedisClient) -> list[str]:
    """Every run in the store (`hx:run:{id}`; not its events' or channel's keys)."""
    keys = [bytes(k).decode() async for k in redis.scan_iter(match="hx:run:*", count=1000)]
    return [run_id for key in keys if (run_id := run_id_of(key)) is not None]


async def read_runs(redis: RedisClient) -> list[StoredRun]:
    store = RunStore(redis)
    runs = []
    for run_id in await run_ids(redis):
        entries: list[tuple[bytes, dict[bytes, bytes]]] = await redis.xrange(events_key(run_id))  # type: ignore[assignment]
        events = [(entry.decode(), fields.get(b"type", b"").decode()) for entry, fields in entries]
        info = await store.info(run_id)
        starts = [
            _start(entry.decode(), fields.get(b"data", b"{}"), info.created_at)
            for entry, fields in entries
            if fields.get(b"type") == b"run.started"
        ]
        runs.append(StoredRun(info, events, starts))
    return runs


def _start(event_id: str, data: bytes, created_at: float) -> str:
    at_s = int(event_id.partition("-")[0]) / 1000 - created_at
    started = json.loads(data)
    return f"+{at_s:.1f} s on {started.get('worker')} at turn {started.get('turn')}"


@dataclass
class Report:
    asks: int = 0
    attempts: int = 0
    runs: int = 0
    orphaned: int = 0
    """Runs an attempt made whose client never heard their end (it tried again instead)."""
    interrupted: int = 0
    """Runs an interrupted submit left unqueued (no client was told of them), ended as
    failed by a worker: not accepted, so not a failure."""
    statuses: Counter[str] = field(default_factory=Counter)
    failed: Counter[str] = field(default_factory=Counter)
    """Failed (or timed-out) runs by reason."""
    lost: int = 0
    unfinished: int = 0
    unanswered: int = 0
    """Clients that got no answer at all in their attempts."""
    duplicated_turns: int = 0
    unlogged_turns: int = 0
    diverged: int = 0
    miscounted: int = 0
    missing_events: int = 0
    repeated_events: int = 0
    misreported: int = 0
    internal_errors: int = 0
    no_retry_after: int = 0
    resumes: int = 0
    cap_peak: int = 0
    latency_clean_ms: list[float] = field(default_factory=list)
    latency_taken_over_ms: list[float] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    slowest: list[tuple[float, str]] = field(default_factory=list)
    """Each run's time and where it went, for the slowest to be shown."""

    def problem(self, counter: str, text: str) -> None:
        setattr(self, counter, getattr(self, counter) + 1)
        self.problems.append(text)

    @property
    def goals_met(self) -> bool:
        zero = (
            self.lost,
            self.unfinished,
            self.unanswered,
            self.duplicated_turns,
            self.unlogged_turns,
            self.diverged,
            self.miscounted,
            self.missing_events,
            self.repeated_events,
            self.misreported,
            self.internal_errors,
            self.no_retry_after,
            sum(self.failed.values()),
        )
        return not any(zero) and self.cap_peak <= SEARCH_CAP

    def table(self) -> str:
        rows = [
            ("asks (clients) / their attempts", f"{self.asks} / {self.attempts}"),
            (
                "runs in the store",
                f"{self.runs} ({self.orphaned} left by a client that tried again, "
                f"{self.interrupted} of them never queued)",
            ),
            ("completed", str(self.statuses["completed"])),
            ("failed, by reason", _reasons(self.failed)),
            ("lost (accepted, not in the store)", str(self.lost)),
            ("unfinished at the end", str(self.unfinished)),
            ("clients never answered", str(self.unanswered)),
            ("duplicated or missing turns", str(self.duplicated_turns)),
            ("turns the policy never gave", str(self.unlogged_turns)),
            ("histories the policy saw diverge", str(self.diverged)),
            ("counts unequal (rounds, searches, usage)", str(self.miscounted)),
            (
                "events missing / repeated at a client",
                f"{self.missing_events} / {self.repeated_events}",
            ),
            ("streams resumed", str(self.resumes)),
            ("answers told unlike the store's", str(self.misreported)),
            (
                "500s to a client / 429, 503 without Retry-After",
                f"{self.internal_errors} / {self.no_retry_after}",
            ),
            ("upstream searches in flight, peak (cap)", f"{self.cap_peak} ({SEARCH_CAP})"),
            (
                "submitted to finished, not taken over: p50 / p99",
                _percentiles(self.latency_clean_ms),
            ),
            (
                "submitted to finished, taken over: p50 / p99",
                _percentiles(self.latency_taken_over_ms),
            ),
        ]
        width = max(len(name) for name, _ in rows)
        lines = [f"| {'':<{width}} | |", f"| {'-' * width} | --- |"]
        lines += [f"| {name:<{width}} | {value} |" for name, value in rows]
        return "\n".join(lines)


def check(
    clients: list[Client], runs: list[StoredRun], answered: list[Answered], cap_peak: int
) -> Report:
    report = Report(asks=len(clients), runs=len(runs), cap_peak=cap_peak)
    by_tag = {run.tag: run for run in runs if run.tag}
    by_id = {run.info.id: run for run in runs}
    log: defaultdict[str, list[Answered]] = defaultdict(list)
    for entry in answered:
        match = TAG.search(entry.user)
        if match:
            log[match.group(0)].append(entry)
    heard: set[str] = set()
    for client in clients:
        report.attempts += len(client.attempts)
        if client.answered is None:
            report.problem(
                "unanswered", f"ask {client.ask.number}: no attempt answered ({_outcomes(client)})"
            )
        for attempt in client.attempts:
            _check_attempt(report, attempt, by_tag.get(attempt.tag), by_id, heard)
    if cap_peak > SEARCH_CAP:
        report.problems.append(f"the fake SerpAPI had {cap_peak} searches in flight at once")
    for run in runs:
        told = run.info.id in heard
        if not told:
            report.orphaned += 1
        if not told and run.info.result and run.info.result.error == SUBMIT_INTERRUPTED:
            report.interrupted += 1
            continue
        _check_run(report, run, log.get(run.tag or "", []))
    return report


def _check_attempt(
    report: Report,
    attempt: Attempt,
    run: StoredRun | None,
    by_id: dict[str, StoredRun],
    heard: set[str],
) -> None:
    if attempt.http_status == 500:
        report.problem("internal_errors", f"{attempt.tag}: a 500 ({attempt.outcome})")
    if attempt.retry_after_missing:
        report.problem(
            "no_retry_after", f"{attempt.tag}: {attempt.http_status} without Retry-After"
        )
    if attempt.run_id is not None:
        run = by_id.get(attempt.run_id)
        if run is None:
            report.problem(
                "lost", f"{attempt.tag}: run {attempt.run_id} accepted, not in the store"
            )
            return
    if run is None or attempt.outcome != "answered":
        return
    heard.add(run.info.id)
    report.resumes += attempt.resumes
    told = (attempt.status, attempt.answer)
    stored = (run.info.status, run.info.result.answer if run.info.result else None)
    if (
        attempt.status is not None
        and told != stored
        and not attempt.status.startswith("finish_reason")
    ):
        report.problem("misreported", f"{attempt.tag}: told {told}, the store says {stored}")
    if attempt.events:
        _check_events(report, attempt, run)


def _check_events(report: Report, attempt: Attempt, run: StoredRun) -> None:
    expected = [event_id for event_id, _ in run.events]
    got = attempt.events
    repeated = len(got) - len(set(got))
    missing = len(set(expected) - set(got))
    if repeated:
        report.problem("repeated_events", f"{attempt.tag}: {repeated} events twice")
    if missing:
        report.problem(
            "missing_events", f"{attempt.tag}: {missing} of {len(expected)} events missing"
        )
    if not repeated and not missing and got != expected:
        report.problem("repeated_events", f"{attempt.tag}: events out of order")


def _check_run(report: Report, run: StoredRun, answered: list[Answered]) -> None:
    info, name = run.info, run.tag or run.info.id
    report.statuses[info.status] += 1
    finished = [event_id for event_id, kind in run.events if kind == "run.finished"]
    if info.result is None or len(finished) != 1:
        report.problem(
            "unfinished", f"{name}: status {info.status}, {len(finished)} run.finished events"
        )
        return
    result = info.result
    if info.status != "completed":
        report.failed[_reason(result.error)] += 1
        report.problems.append(
            f"{name} ({info.id}): {info.status}: {result.error}; started {'; '.join(run.starts)}"
        )
    latency = report.latency_taken_over_ms if info.attempts > 1 else report.latency_clean_ms
    wall_s = (info.finished_at or info.created_at) - info.created_at  # by Redis's clock
    latency.append(wall_s * 1000)
    took = result.latency_ms
    report.slowest.append(
        (
            wall_s,
            f"{name} ({info.id}): {wall_s:.1f} s, {info.attempts} attempts — "
            f"queued {took.queue_ms / 1000:.1f} s, policy {took.policy_ms / 1000:.1f} s, "
            f"tools {took.tools_ms / 1000:.1f} s, the rest {took.overhead_ms / 1000:.1f} s; "
            f"started {'; '.join(run.starts)}",
        )
    )
    turns = result.trajectory
    if [t.index for t in turns] != list(range(len(turns))):
        report.problem("duplicated_turns", f"{name}: turns {[t.index for t in turns]}")
    rounds = sum(t.kind == "tool_calls" for t in turns)
    searches = sum(len(tool.searches) for t in turns for tool in t.tools)
    usage = (sum(t.prompt_tokens for t in turns), sum(t.completion_tokens for t in turns))
    counted = (
        result.tool_rounds,
        result.tool_invocations,
        (result.usage.prompt_tokens, result.usage.completion_tokens),
    )
    if counted != (rounds, searches, usage):
        report.problem(
            "miscounted",
            f"{name}: counted {counted}, the trajectory says {(rounds, searches, usage)}",
        )
    _check_against_log(report, name, run, answered)


def _check_against_log(report: Report, name: str, run: StoredRun, answered: list[Answered]) -> None:
    """Every turn kept is one the policy gave, asked with exactly the turns before it; no
    request the policy answered for the run saw a history other than the kept one's."""
    turns = run.info.result.trajectory if run.info.result else []
    kept = [digest(t.raw) for t in turns]
    asked_after_end = len(kept) - (1 if run.info.status == "completed" else 0)
    for entry in answered:
        depth = len(entry.history)
        if entry.history != kept[:depth] or depth > asked_after_end:
            report.problem(
                "diverged",
                f"{name}: the policy was asked after turns {entry.history}, the run kept {kept}",
            )
            return
    for k, turn in enumerate(turns):
        given = [
            e
            for e in answered
            if e.history == kept[:k]
            and e.answer == turn.raw
            and (e.prompt_tokens, e.completion_tokens)
            == (turn.prompt_tokens, turn.completion_tokens)
        ]
        if not given:
            report.problem("unlogged_turns", f"{name}: turn {k} is no answer the policy gave")


def _reason(error: str | None) -> str:
    """A failure's reason without its particulars (ids, counts, seconds)."""
    return re.sub(r"\d+(\.\d+)?", "N", (error or "no reason given"))[:100]


def _reasons(failed: Counter[str]) -> str:
    if not failed:
        return "0"
    return f"{sum(failed.values())}: " + "; ".join(
        f"{n} × {why}" for why, n in failed.most_common()
    )


def _percentiles(values: list[float]) -> str:
    if not values:
        return "—"
    if len(values) == 1:
        return f"{values[0] / 1000:.1f} s (1 run)"
    cuts = statistics.quantiles(values, n=100, method="inclusive")
    return f"{cuts[49] / 1000:.1f} s / {cuts[98] / 1000:.1f} s ({len(values)} runs)"


def _outcomes(client: Client) -> str:
    return ", ".join(f"{a.outcome or '?'} at {a.at_s:.1f} s" for a in client.attempts)
