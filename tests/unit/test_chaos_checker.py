"""The campaign's history checker, fed histories with one fault each: it must see every
one. And its fault schedule: the same seed draws the same schedule."""

import random

from hypereyes_api.runs import (
    Latency,
    RunInfo,
    RunRequest,
    RunResult,
    SearchRecord,
    ToolRecord,
    TurnRecord,
    Usage,
)
from hypereyes_harness.faults import SEARCH_CAP
from hypereyes_orchestrator.store import SUBMIT_INTERRUPTED
from hypereyes_policy_sim.requestlog import Answered, digest
from tests.chaos.checker import StoredRun, check
from tests.chaos.driver import Ask, Attempt, Client, tag
from tests.chaos.faults import CI, FULL, KINDS, schedule

LOOK = '<reason>look</reason><tool_call>{"name": "image_search"}</tool_call>'
READ = '<reason>read</reason><tool_call>{"name": "text_search"}</tool_call>'
ANSWER = "<reason>r</reason><answer>A telescope.</answer>"
TURNS = (LOOK, READ, ANSWER)


def turn(index: int, raw: str) -> TurnRecord:
    searches = [SearchRecord(target="img_0", items=3)] if raw != ANSWER else []
    tools = [ToolRecord(name="image_search", arguments={}, searches=searches, content="")]
    return TurnRecord(
        index=index,
        raw=raw,
        kind="answer" if raw == ANSWER else "tool_calls",
        tools=tools if raw != ANSWER else [],
        prompt_tokens=100 * (index + 1),
        completion_tokens=10,
        finish_reason="stop",
        policy_ms=1.0,
    )


def history(number: int, trajectory: list[TurnRecord], ids: list[str]) -> StoredRun:
    """A run of ask `number`'s first attempt, completed with `trajectory`."""
    turns = [t for t in trajectory if t.kind == "tool_calls"]
    result = RunResult(
        status="completed",
        answer="A telescope.",
        usage=Usage(
            prompt_tokens=sum(t.prompt_tokens for t in trajectory),
            completion_tokens=sum(t.completion_tokens for t in trajectory),
        ),
        tool_rounds=len(turns),
        tool_invocations=sum(len(tool.searches) for t in turns for tool in t.tools),
        images=1,
        latency_ms=Latency(total_ms=1000, policy_ms=800, tools_ms=100, overhead_ms=100),
        trajectory=trajectory,
    )
    info = RunInfo(
        id=f"run_{number}",
        status="completed",
        request=RunRequest(question=f"What is it? {tag(number, 0)}"),
        attempts=1,
        turns=len(trajectory),
        created_at=0.0,
        result=result,
    )
    events = [(i, "run.finished" if i == ids[-1] else "turn.started") for i in ids]
    return StoredRun(info, events)


def asked(number: int, turns: tuple[str, ...] = TURNS) -> list[Answered]:
    """What policy-sim logs of a run that went turn by turn."""
    return [
        Answered(
            user=f"What is it? {tag(number, 0)}",
            history=[digest(t) for t in turns[:k]],
            answer=raw,
            prompt_tokens=100 * (k + 1),
            completion_tokens=10,
        )
        for k, raw in enumerate(turns)
    ]


def client(number: int, events: list[str], run_id: str | None = None) -> Client:
    attempt = Attempt(
        tag(number, 0),
        gateway=0,
        run_id=run_id or f"run_{number}",
        http_status=200,
        outcome="answered",
        status="completed",
        answer="A telescope.",
        events=events,
    )
    return Client(Ask(number, 0.0, "sse", "What is it?", None), [attempt])


IDS = ["1-0", "2-0", "3-0", "4-0"]


def clean() -> tuple[list[Client], list[StoredRun], list[Answered]]:
    trajectory = [turn(k, raw) for k, raw in enumerate(TURNS)]
    return [client(0, IDS)], [history(0, trajectory, IDS)], asked(0)


def test_a_clean_history_meets_every_goal() -> None:
    report = check(*clean(), cap_peak=SEARCH_CAP)
    assert report.goals_met, report.problems
    assert (report.runs, report.statuses["completed"], report.orphaned) == (1, 1, 0)
    assert "| completed" in report.table()


def test_a_run_no_client_was_told_of_and_never_queued_is_no_failure() -> None:
    """An interrupted submit's run, ended by a worker: its client was answered with an
    error (or never) and tried again; the run was not accepted, so it is not a failure.
    The same end for a run a client was told of is one."""
    clients, runs, log = clean()
    never = history(1, [], ["9-0"])
    never.info.status, never.info.result = "failed", RunResult.empty("failed", SUBMIT_INTERRUPTED)
    report = check(clients, [*runs, never], log, cap_peak=SEARCH_CAP)
    assert report.goals_met, report.problems
    assert (report.interrupted, report.orphaned) == (1, 1)
    told = [*clients, client(1, ["9-0"])]
    assert not check(told, [*runs, never], log, cap_peak=SEARCH_CAP).goals_met


def test_a_turn_kept_twice_is_seen_twice_over() -> None:
    clients, _, log = clean()
    twice = [turn(0, LOOK), turn(1, READ), turn(1, READ), turn(2, ANSWER)]
    report = check(clients, [history(0, twice, IDS)], log, cap_peak=1)
    assert report.duplicated_turns == 1 and not report.goals_met


def test_a_policy_asked_with_a_turn_run_twice_into_its_history_is_caught() -> None:
    clients, runs, log = clean()
    log.append(Answered(user=log[0].user, history=[digest(LOOK)] * 2, answer=READ,
                        prompt_tokens=1, completion_tokens=1))  # fmt: skip
    report = check(clients, runs, log, cap_peak=1)
    assert report.diverged == 1 and not report.goals_met


def test_a_turn_the_policy_never_gave_is_caught() -> None:
    clients, runs, log = clean()
    report = check(clients, runs, [log[0], log[2]], 1)  # turn 1 was never answered
    assert (report.unlogged_turns, report.diverged) == (1, 0) and not report.goals_met


def test_events_missing_repeated_or_out_of_order_at_a_client_are_caught() -> None:
    _, runs, log = clean()
    assert check([client(0, IDS[:2] + IDS[3:])], runs, log, 1).missing_events == 1
    assert check([client(0, IDS[:2] + IDS[1:])], runs, log, 1).repeated_events == 1
    assert check([client(0, [IDS[1], IDS[0], *IDS[2:]])], runs, log, 1).repeated_events == 1


def test_an_accepted_run_missing_from_the_store_is_lost() -> None:
    report = check([client(0, IDS, run_id="run_gone")], [], [], cap_peak=1)
    assert report.lost == 1 and not report.goals_met


def test_miscounted_usage_and_a_search_cap_breach_are_caught() -> None:
    clients, runs, log = clean()
    result = runs[0].info.result
    assert result is not None
    result.usage.prompt_tokens += 1
    report = check(clients, runs, log, cap_peak=SEARCH_CAP + 1)
    assert report.miscounted == 1 and not report.goals_met
    assert any("in flight at once" in p for p in report.problems)


def test_the_schedule_is_the_seeds_and_holds_every_fault_asked_for() -> None:
    assert schedule(FULL, random.Random(7)) == schedule(FULL, random.Random(7))
    assert schedule(FULL, random.Random(7)) != schedule(FULL, random.Random(8))
    faults = schedule(CI, random.Random(1))
    assert sorted(f.kind for f in faults) == sorted(KINDS)
    assert all(0 < f.at_s < CI.window_s for f in faults)
    assert [f.at_s for f in faults] == sorted(f.at_s for f in faults)
