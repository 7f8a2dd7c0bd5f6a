"""`hypereyes eval` against the real stack (processes, real Redis): run → judge → report on
a slice of the demo benchmark, resume after a killed run, replays that make no upstream
call and repeat themselves, 429s waited out, and the LLM judge against a fake judge."""

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from demo.bench.build import HERE as DEMO_BENCH
from hypereyes.protocol.prompts import judge_prompt
from hypereyes_cli.main import main
from hypereyes_eval import records
from hypereyes_eval.judges import gold_text
from hypereyes_eval.judges.llm import LLMJudge
from hypereyes_eval.records import Record
from hypereyes_eval.report import markdown
from hypereyes_eval.scoring import by_category
from hypereyes_harness.procs import ROOT, start_fake_judge, start_fake_serpapi
from hypereyes_harness.stack import Stack, stack
from tests.conftest import FAKE_SERPAPI_KEY

DEMO_ROWS = [json.loads(line) for line in (DEMO_BENCH / "demo.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def local() -> Iterator[Stack]:
    """The stack on the demo corpus, as `hypereyes up` runs it."""
    with stack(GATEWAY_RATE_LIMIT_RPM=60_000, GATEWAY_MAX_CONCURRENT_RUNS=64) as running:
        yield running


@pytest.fixture(scope="module")
def judge() -> Iterator[str]:
    proc, url = start_fake_judge()
    yield url
    proc.stop()


@pytest.fixture
def fake_judge(judge: str) -> str:
    httpx.post(f"{judge}/_control/reset").raise_for_status()
    return judge


def demo_slice(path: Path, per_category: int, *extra: dict[str, Any]) -> Path:
    """The first items of each category of the demo benchmark, then `extra` rows."""
    taken: dict[str, int] = {}
    rows = []
    for row in DEMO_ROWS:
        if taken.get(row["category"], 0) < per_category:
            taken[row["category"]] = taken.get(row["category"], 0) + 1
            rows.append(row)
    path.write_text("\n".join(json.dumps(r) for r in [*rows, *extra]) + "\n")
    return path


def hx(*args: object) -> None:
    main(["eval", *(str(a) for a in args)])


def asked(running: Stack, bench: Path, out: Path, *args: object) -> list[Record]:
    hx(
        "run", bench, "--images-root", DEMO_BENCH, "--base-url", running.gateway,
        "--api-key", running.keys[0], "--out", out, *args,
    )  # fmt: skip
    return records.read(out)


def test_run_judge_report_on_a_slice_of_the_demo_benchmark(
    local: Stack, fake_judge: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = {"id": "gone", "question": "What is this?", "images": ["nowhere.jpg"],
               "answers": ["x"], "category": "single-image"}  # fmt: skip
    bench = demo_slice(tmp_path / "slice.jsonl", 2, missing)
    out = tmp_path / "results.jsonl"
    results = {r.id: r for r in asked(local, bench, out, "--concurrency", 4)}
    assert len(results) == 7
    gone = results.pop("gone")
    assert (gone.status, gone.error_kind, gone.run_id) == ("error", "image", None)
    assert "nowhere.jpg" in (gone.error or "") and gone.judgement and not gone.correct
    for record in results.values():
        assert record.status == "completed" and record.run_id and record.answer
        assert record.usage and record.usage.total_tokens > 0
        assert record.tool_rounds == 2 and (record.tool_invocations or 0) >= 2
        assert record.trajectory and record.trajectory[-1].kind == "answer"
        assert record.options["max_turns"] == 19 and record.options["max_tool_calls"] == 18
        assert record.judgement and record.judgement.judge == "match"
    multi = [r for r in results.values() if r.category == "multi-entity"]
    assert len(multi) == 2 and all(r.correct for r in multi)  # every entity named
    shown = capsys.readouterr()
    assert "asking 7 items (of 7;" in shown.err and "multi-entity" in shown.out

    hx("judge", out, "--judge-url", f"{fake_judge}/v1", "--judge-model", "fake-judge")
    rejudged = {r.id: r for r in records.read(out)}
    assert rejudged.keys() == {*results, "gone"}
    assert rejudged["gone"].judgement and rejudged["gone"].judgement.correct is False
    for id, record in results.items():
        verdict = rejudged[id].judgement
        assert verdict and verdict.judge == "llm:fake-judge" and len(verdict.raw) == 1
        assert verdict.confidence == 90 and verdict.reasoning
        assert rejudged[id].run_id == record.run_id  # judged again, not asked again
    sent = httpx.get(f"{fake_judge}/_control/requests").json()["prompts"]
    expected = [
        judge_prompt(r.question, r.answer or "", gold_text(r.answers)) for r in results.values()
    ]
    assert sorted(sent) == sorted(expected)
    assert all(rejudged[r.id].correct for r in multi)

    hx("report", out)
    md, page = out.with_suffix(".md").read_text(), out.with_suffix(".html").read_text()
    whole = by_category(list(rejudged.values()))[0]
    assert whole.cas is not None and f"| all | 7 | {whole.acc * 100:.1f} |" in md
    assert f"{whole.cas:.3f}" in md
    assert all(f"| {c} |" in md for c in ("multi-entity", "mosaic-lookup", "single-image"))
    assert page.count('src="data:image/png;base64,') == 3 and "<table>" in page


def test_an_interrupted_run_resumes_with_what_is_left(
    local: Stack, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bench = demo_slice(tmp_path / "slice.jsonl", 4)
    out = tmp_path / "results.jsonl"
    argv = [
        sys.executable, "-m", "hypereyes_cli", "eval", "run", str(bench), "--images-root",
        str(DEMO_BENCH), "--base-url", local.gateway, "--api-key", local.keys[0], "--out",
        str(out), "--concurrency", "1",
    ]  # fmt: skip
    first = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not (out.exists() and out.read_text().count("\n") >= 2):
        assert time.monotonic() < deadline and first.poll() is None, "no records came"
        time.sleep(0.02)
    first.send_signal(signal.SIGKILL)
    first.wait()
    done = len(records.read(out))
    assert 2 <= done < 12
    capsys.readouterr()

    results = asked(local, bench, out, "--concurrency", 4)
    assert f"asking {12 - done} items (of 12;" in capsys.readouterr().err
    assert len(results) == 12 and all(r.status == "completed" for r in results)
    assert len(out.read_text().splitlines()) == 12  # nothing asked twice, no torn line
    with pytest.raises(SystemExit, match="other options"):
        asked(local, bench, out, "--budget", "training")


def test_a_refused_key_or_a_wrong_url_stops_the_evaluation_with_nothing_recorded(
    local: Stack, tmp_path: Path
) -> None:
    bench = demo_slice(tmp_path / "slice.jsonl", 1)
    out = tmp_path / "results.jsonl"
    argv = ["run", bench, "--images-root", DEMO_BENCH, "--out", out]
    with pytest.raises(SystemExit, match=r"refused the API key \(HTTP 401"):
        hx(*argv, "--base-url", local.gateway, "--api-key", "hx-not-a-key")
    with pytest.raises(SystemExit, match="can't be reached"):
        hx(*argv, "--base-url", "http://127.0.0.1:9", "--api-key", local.keys[0])
    assert records.read(out) == []


@pytest.fixture(scope="module")
def upstream() -> Iterator[tuple[Stack, str]]:
    """The stack on the serpapi backend, pointed at the fake SerpAPI (which counts calls)."""
    fake, url = start_fake_serpapi()
    env = {
        "SEARCH_BACKEND": "serpapi",
        "SERPAPI_API_KEY": FAKE_SERPAPI_KEY,
        "SERPAPI_BASE_URL": url,
        "SERPAPI_BACKOFF_S": "0.01",
        "SEARCH_URL_SIGNING_KEY": "test-signing-key",
    }
    try:
        with stack(adapter_env=env, GATEWAY_RATE_LIMIT_RPM=60_000) as running:
            yield running, url
    finally:
        fake.stop()


def upstream_calls(fake: str) -> int:
    calls: int = httpx.get(f"{fake}/_control/stats").json()["requests"]
    return calls


def replayable(record: Record) -> list[Any]:
    """A trajectory without its timings: what the policy said and was shown."""
    assert record.trajectory is not None
    return [
        (t.raw, t.kind, t.observation, t.attached, [tool.model_dump() for tool in t.tools])
        for t in record.trajectory
    ]


def test_a_replayed_evaluation_makes_no_upstream_call_and_repeats_itself(
    upstream: tuple[Stack, str], tmp_path: Path
) -> None:
    running, fake = upstream
    bench = demo_slice(tmp_path / "slice.jsonl", 1)
    httpx.post(f"{fake}/_control/reset").raise_for_status()
    recorded = asked(running, bench, tmp_path / "record.jsonl", "--record")
    assert all(r.status == "completed" for r in recorded)
    assert upstream_calls(fake) > 0
    assert recorded[0].options["search_cache"] == {"mode": "record", "namespace": "eval-slice"}

    httpx.post(f"{fake}/_control/reset").raise_for_status()
    first = asked(running, bench, tmp_path / "a.jsonl", "--replay")
    second = asked(running, bench, tmp_path / "b.jsonl", "--replay")
    assert upstream_calls(fake) == 0
    first, second, recorded = (sorted(x, key=lambda r: r.id) for x in (first, second, recorded))
    for a, b, r in zip(first, second, recorded, strict=True):
        assert a.status == b.status == "completed"
        searches = [s for t in a.trajectory or [] for tool in t.tools for s in tool.searches]
        assert searches and all(s.cached and s.error is None for s in searches)
        assert replayable(a) == replayable(b)
        assert a.answer == b.answer == r.answer
    timings = ("p50_ms", "p95_ms")
    same = [
        {k: v for k, v in vars(s).items() if k not in timings}
        for s in (*by_category(first), *by_category(second))
    ]
    assert same[: len(same) // 2] == same[len(same) // 2 :]
    assert markdown(first).split("| p95 s |")[0] == markdown(second).split("| p95 s |")[0]

    # A search never recorded is a cache miss the policy is shown, and still not upstream.
    other = tmp_path / "other.jsonl"
    other.write_text(json.dumps({"id": "new", "question": "Grace Hopper and COBOL?",
                                 "answers": ["COBOL"]}) + "\n")  # fmt: skip
    (missed,) = asked(running, other, tmp_path / "c.jsonl", "--replay", "--namespace", "eval-slice")
    errors = [s.error for t in missed.trajectory or [] for tool in t.tools for s in tool.searches]
    assert errors and all(e and "replay" in e for e in errors)
    assert upstream_calls(fake) == 0


@pytest.mark.procs
def test_429s_are_waited_out_and_recording_can_be_refused(tmp_path: Path) -> None:
    with stack(
        sim_env={"SIM_TTFT_MS": "150"},
        GATEWAY_MAX_CONCURRENT_RUNS=1,
        GATEWAY_RATE_LIMIT_RPM=60_000,
        GATEWAY_SEARCH_RECORDING="false",
    ) as running:
        bench = demo_slice(tmp_path / "slice.jsonl", 1)
        results = asked(running, bench, tmp_path / "results.jsonl", "--concurrency", 3)
        assert all(r.status == "completed" for r in results)
        assert sum(r.asks for r in results) > len(results)  # some were refused, then waited
        refused = asked(running, bench, tmp_path / "record.jsonl", "--record")
    assert {(r.status, r.error_kind, r.http_status) for r in refused} == {("error", "refused", 403)}
    assert "GATEWAY_SEARCH_RECORDING" in (refused[0].error or "")


@pytest.mark.parametrize(
    "replies, correct, attempts",
    [
        (['{"extracted_final_answer": "STS-93", "reasoning": "same", "correct": "yes", '
          '"confidence": 95}'], True, 1),
        (['```json\n{"extracted_final_answer": "x", "reasoning": "differs", "correct": "No", '
          '"confidence": "80%"}\n```'], False, 1),
        (['{"extracted_final_answer": "STS-93", "correct": "yes"', "The answer is correct.",
          '{"extracted_final_answer": "STS-93", "reasoning": "ok", "correct": "yes", '
          '"confidence": 70}'], True, 3),
        (["I'm sorry, but I can't help with that."] * 3, None, 3),
        (['{"extracted_final_answer": "a", "reasoning": "b", "correct": "maybe", '
          '"confidence": 50}'] * 3, None, 3),
    ],
    ids=["paper-json", "fenced", "retried", "refusal", "not-yes-or-no"],
)  # fmt: skip
async def test_the_llm_judge_parses_strictly_retries_and_keeps_every_reply(
    fake_judge: str, replies: list[str], correct: bool | None, attempts: int
) -> None:
    httpx.post(f"{fake_judge}/_control/replies", json=replies).raise_for_status()
    judge = LLMJudge(f"{fake_judge}/v1", "fake-judge")
    verdict = await judge.judge("Which mission?", "It was STS-93.", ["STS-93", "STS 93"])
    await judge.aclose()
    assert verdict.correct is correct
    assert verdict.raw == replies[:attempts]
    sent = httpx.get(f"{fake_judge}/_control/requests").json()["prompts"]
    assert (
        sent
        == [judge_prompt("Which mission?", "It was STS-93.", "STS-93 (also accepted: STS 93)")]
        * attempts
    )
    if correct is None:
        assert verdict.error and "unparseable" in verdict.error
    else:
        assert verdict.error is None and verdict.extracted_final_answer and verdict.reasoning
        assert verdict.confidence in (95, 80, 70)


def test_an_unreachable_judge_model_leaves_the_results_as_they_were(tmp_path: Path) -> None:
    out = tmp_path / "results.jsonl"
    record = Record(
        id="1", bench="b", question="Q?", answers=["a"], options={}, status="completed", answer="a"
    )
    out.write_text(record.model_dump_json() + "\n")
    before = out.read_bytes()
    with pytest.raises(SystemExit, match="the judge model failed: APIConnectionError"):
        hx("judge", out, "--judge-url", "http://127.0.0.1:9/v1", "--judge-model", "judge")
    assert out.read_bytes() == before
