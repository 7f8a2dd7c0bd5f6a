"""The k6 suite (loadtests/) against the real stack: every script's smoke passes, its bad
requests get their 4xx, dropped streams resume with nothing missing or twice, what k6
records lands in a real Prometheus under the names the load-test dashboard queries, a
broken SLO fails the run, and ramp reports each stage and the knee."""

import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from loadtests.__main__ import SCRIPTS, k6_env, parse, run_k6
from loadtests.mosaics import build
from loadtests.profiles import FAST
from loadtests.prometheus import prometheus
from loadtests.stack import Stack, local_stack
from tests.unit.test_dashboards import K6_METRICS, K6_ON_TROUBLE

ROOT = Path(__file__).parents[2]


TURN_MS = 100
"""policy-sim's time per turn here: a run lasts 300 ms or more, so a stream dropped 100 ms
in (the fast profile's drop) is mid-run on any machine; with no latency at all a run can
end first (60–100 ms on this one), and then there is nothing to resume."""


@pytest.fixture(scope="module")
def loaded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Stack, str, Path]]:
    """The stack (the fast profile with a 100-ms turn, one worker), its Prometheus, the
    images' manifest."""
    manifest = build(tmp_path_factory.mktemp("images"), 16)
    profile = dataclasses.replace(FAST, policy={"SIM_TTFT_MS": str(TURN_MS)})
    with local_stack(profile, workers=1, keys=8) as stack, prometheus(stack.ports) as prom:
        yield stack, prom.url, manifest


def k6(
    loaded: tuple[Stack, str, Path], results: Path, *argv: str, **env: str
) -> tuple[int, dict[str, Any]]:
    """A script's k6 run against the stack, remote-writing; its exit code and summary."""
    stack, prom, manifest = loaded
    args = parse(["--profile", "fast", "--results", str(results), *argv])
    code = run_k6(
        args, k6_env(args, stack.gateway, stack.keys, manifest) | env, f"{prom}/api/v1/write"
    )
    summary: dict[str, Any] = json.loads(
        (results / f"{args.script}-{args.scenario}.json").read_text()
    )
    return code, summary


def count(summary: dict[str, Any], metric: str) -> float:
    found = summary["metrics"].get(metric)
    return float(found["values"]["count"]) if found else 0.0


def test_every_script_passes_smoke_and_lands_in_prometheus(
    loaded: tuple[Stack, str, Path], tmp_path: Path
) -> None:
    for script in SCRIPTS:
        # The fast profile drops 100 ms in: after the gateway names the run (tens of ms,
        # even on a loaded machine), before it ends (3 turns of TURN_MS).
        argv = ("--script", script, "--bad-share", "0.5")
        code, summary = k6(loaded, tmp_path, *argv)
        assert code == 0, (script, (tmp_path / f"{script}-smoke.md").read_text())
        # 8 iterations, half of them bad: each kind once, each its own 4xx.
        assert count(summary, "bad_requests") == 4 and count(summary, "bad_wrong_status") == 0
        # A stream dropped before the gateway named its run has nothing to resume: counted
        # apart, as the script does on any machine too slow for the drop's timing.
        unresumable = count(summary, "drops_before_run_queued")
        assert count(summary, "requests") == (4 - unresumable if script != "sessions" else 12)
        assert summary["metrics"]["failed"]["values"]["rate"] == 0
        report = summary["hypereyes"]
        assert (report["script"], report["scenario"]) == (script, "smoke")
        assert report["slo"]["e2e_p95_ms"] == FAST.slo_e2e_p95_ms
        if script == "stream":  # half the good streams were dropped, then resumed
            assert count(summary, "resumed_streams") + unresumable == 2
            assert count(summary, "resume_missing_events") == 0
            assert count(summary, "resume_duplicated_events") == 0
    # k6 pushes its last samples before it exits.
    _, prom, _ = loaded
    names = set(httpx.get(f"{prom}/api/v1/label/__name__/values").json()["data"])
    assert names >= K6_METRICS - K6_ON_TROUBLE, sorted(K6_METRICS - K6_ON_TROUBLE - names)


def test_a_broken_slo_fails_the_run(loaded: tuple[Stack, str, Path], tmp_path: Path) -> None:
    steady = ("--scenario", "steady", "--rate", "1", "--duration", "4s")
    code, summary = k6(loaded, tmp_path, "--script", "ask", *steady, "--slo-e2e-p95-ms", "1")
    assert code == 99, "k6 exits 99 when a threshold is crossed"
    thresholds = summary["metrics"]["ask_duration"]["thresholds"]
    assert thresholds == {"p(95)<1": {"ok": False}}
    assert "ask_duration: `p(95)<1` broken" in (tmp_path / "ask-steady.md").read_text()


def test_a_smoke_reports_latency_but_holds_only_what_is_a_bug(
    loaded: tuple[Stack, str, Path], tmp_path: Path
) -> None:
    code, summary = k6(loaded, tmp_path, "--script", "ask", "--slo-e2e-p95-ms", "1")
    assert code == 0  # a slow machine doesn't fail the suite's smoke
    assert "thresholds" not in summary["metrics"]["ask_duration"]
    assert summary["metrics"]["server_errors"]["thresholds"] == {"count==0": {"ok": True}}


def test_ramp_reports_each_stage_and_the_knee(
    loaded: tuple[Stack, str, Path], tmp_path: Path
) -> None:
    argv = ("--scenario", "ramp", "--ramp-rates", "2,4", "--stage-s", "3")
    code, summary = k6(loaded, tmp_path, *argv)
    assert code == 0, (tmp_path / "ask-ramp.md").read_text()
    stages = summary["hypereyes"]["stages"]
    assert [s["rate"] for s in stages] == [2, 4]
    assert all(s["requests"] > 0 and s["completed"] == s["requests"] for s in stages), stages
    assert all(s["met"] for s in stages) and summary["hypereyes"]["knee"] == 4
    # The same load against an SLO nobody meets: no knee, and ramp still passes (past the
    # knee is what it is for), failing only on bugs.
    code, summary = k6(loaded, tmp_path, *argv, "--slo-e2e-p95-ms", "1")
    assert code == 0
    assert summary["hypereyes"]["knee"] is None
    assert "knee: none" in (tmp_path / "ask-ramp.md").read_text()
