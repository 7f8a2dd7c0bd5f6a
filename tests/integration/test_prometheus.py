"""deploy/prometheus: promtool accepts the config and the rules and passes the rules' unit
tests, the rules use only metrics and labels the services export, and a real Prometheus
scraping the whole stack (real processes) records what three runs did.

Needs `prometheus` and `promtool` on PATH (Debian/Ubuntu: apt-get install prometheus).
"""

import importlib
import re
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml
from prometheus_client.metrics import MetricWrapperBase

from demo.mosaics import HERE, MOSAICS
from hypereyes_harness.procs import ROOT
from hypereyes_harness.stack import stack
from hypereyes_harness.supervisor import Process
from loadtests.prometheus import prometheus as local_prometheus
from tests.waits import eventually

PROMETHEUS = ROOT / "deploy" / "prometheus"
CONFIG = PROMETHEUS / "prometheus.yml"
RULE_TESTS = sorted(PROMETHEUS.glob("tests/*.yml"))

#: Each job's targets, by docker-compose service name and port.
JOBS = {
    "gateway": {"gateway:8080"},
    "orchestrator": {"orchestrator:8091"},
    "search-adapter": {"search-adapter:8090"},
    "policy": {"policy-sim:8000", "vllm:8000"},
}
ALERTS = {
    "NoOrchestratorWorker",
    "QueueBacklogGrowing",
    "SearchSaturated",
    "SearchUpstreamErrors",
    "PolicyUnavailable",
    "GatewayErrors",
    "RunsFailing",
    "ServiceTokenRefused",
    "RedisFull",
}
METRICS_MODULES = (
    "hypereyes_gateway.metrics",
    "hypereyes_orchestrator.metrics",
    "hypereyes_search.metrics",
    "hypereyes_policy_sim.metrics",
    "hypereyes.service_token",  # every internal API's
)
#: Labels Prometheus adds to every scraped series, and `server` of job policy.
TARGET_LABELS = {"job", "instance", "server"}
SUFFIXES = {
    "counter": ("_total",),
    "histogram": ("_bucket", "_sum", "_count"),
    "gauge": ("",),
}
MOSAIC = MOSAICS[0]  # two people: 2 tool rounds, 4 invocations under the heuristic policy


def tool(name: str) -> str:
    found = shutil.which(name)
    if found is None:
        pytest.fail(
            f"`{name}` is not on PATH: these tests need Prometheus's `prometheus` and "
            "`promtool` (Debian/Ubuntu: apt-get install prometheus)"
        )
    return found


def promtool(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [tool("promtool"), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def load(path: Path) -> dict[str, Any]:
    document: dict[str, Any] = yaml.safe_load(path.read_text())
    return document


def config() -> dict[str, Any]:
    return load(CONFIG)


def rule_files() -> list[Path]:
    return [CONFIG.parent / name for name in config()["rule_files"]]


def rules() -> Iterator[dict[str, Any]]:
    for path in rule_files():
        for group in load(path)["groups"]:
            yield from group["rules"]


def targets(job: dict[str, Any]) -> set[str]:
    """The job's targets as host:port, from static configs and DNS names alike."""
    found = {t for static in job.get("static_configs", []) for t in static["targets"]}
    for dns in job.get("dns_sd_configs", []):
        found |= {f"{name}:{dns['port']}" for name in dns["names"]}
    return found


# ---------------------------------------------------------------------------------------------
# promtool


@pytest.mark.procs
def test_promtool_accepts_the_config_and_the_rules() -> None:
    checked = promtool("check", "config", CONFIG)
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert rule_files() and all(path.is_file() for path in rule_files())
    checked = promtool("check", "rules", *rule_files())
    assert checked.returncode == 0, checked.stdout + checked.stderr


@pytest.mark.procs
def test_the_rules_unit_tests_pass() -> None:
    assert RULE_TESTS, "no promtool unit tests in deploy/prometheus/tests"
    tested = promtool("test", "rules", *RULE_TESTS)
    assert tested.returncode == 0, tested.stdout + tested.stderr


def test_every_service_is_scraped_under_its_job_name() -> None:
    jobs = {job["job_name"]: job for job in config()["scrape_configs"]}
    assert {name: targets(job) for name, job in jobs.items()} == JOBS
    assert all(job.get("metrics_path", "/metrics") == "/metrics" for job in jobs.values())


def test_recordings_are_named_by_convention_and_alerts_say_what_to_look_at() -> None:
    recorded = [rule["record"] for rule in rules() if "record" in rule]
    assert recorded and len(recorded) == len(set(recorded))
    for name in recorded:
        assert re.fullmatch(r"hypereyes:[a-z0-9_]+:[a-z0-9_]+", name), name
    alerts = {rule["alert"]: rule for rule in rules() if "alert" in rule}
    assert set(alerts) == ALERTS
    for name, alert in alerts.items():
        assert alert["labels"]["severity"] in ("warning", "critical"), name
        assert alert["annotations"]["summary"] and alert["annotations"]["description"], name


def exported() -> dict[str, set[str]]:
    """Every series name the services expose (as scraped: a counter gains `_total`, a
    histogram is its `_bucket`, `_sum` and `_count`), with its label names."""
    names: dict[str, set[str]] = {"up": set()}
    for module in METRICS_MODULES:
        for metric in vars(importlib.import_module(module)).values():
            if isinstance(metric, MetricWrapperBase):
                labels = set(metric._labelnames)
                for suffix in SUFFIXES[str(metric._type)]:
                    names[metric._name + suffix] = labels | (
                        {"le"} if suffix == "_bucket" else set()
                    )
    return names


SELECTOR = re.compile(r"\b((?:hypereyes_|vllm:)[a-zA-Z0-9_:]*|up)\b(?:\{([^}]*)\})?")
MATCHER = re.compile(r"([a-zA-Z_][a-zA-Z0-9_]*)\s*(?:=~|!~|!=|=)")
GROUPING = re.compile(r"\b(?:by|without|on|ignoring)\s*\(([^)]*)\)")


def test_the_rules_use_only_exported_metrics_and_labels() -> None:
    names = exported()
    recorded = {rule["record"] for rule in rules() if "record" in rule}
    every_label = set().union(*names.values()) | TARGET_LABELS
    for rule in rules():
        expr = rule["expr"]
        for name, matchers in SELECTOR.findall(expr):
            assert name in names, f"{rule.get('record') or rule['alert']}: no metric {name}"
            allowed = names[name] | TARGET_LABELS
            for label in MATCHER.findall(matchers):
                assert label in allowed, f"{name} has no label {label}"
        for grouping in GROUPING.findall(expr):
            for label in filter(None, (part.strip() for part in grouping.split(","))):
                assert label in every_label, f"no metric has a label {label}: {expr}"
        recordings = set(re.findall(r"\bhypereyes:[a-z0-9_]+:[a-z0-9_]+", expr))
        assert recordings <= recorded, expr


# ---------------------------------------------------------------------------------------------
# A real Prometheus, scraping the stack


def port_of(proc: Process) -> int:
    args = proc.popen.args
    assert isinstance(args, list), args
    return int(args[args.index("--port") + 1])


async def query(prom: httpx.AsyncClient, expr: str) -> dict[str, float]:
    """An instant query's result, each series by its job label, or by `expr` if it has none."""
    response = await prom.get("/api/v1/query", params={"query": expr})
    response.raise_for_status()
    return {
        str(series["metric"].get("job", expr)): float(series["value"][1])
        for series in response.json()["data"]["result"]
    }


async def ask(http: httpx.AsyncClient, image: bytes) -> dict[str, Any]:
    files = {"image": (MOSAIC.file, image, "image/jpeg")}
    response = await http.post("/v1/ask", data={"question": MOSAIC.question}, files=files)
    assert response.status_code == 200, response.text
    answer: dict[str, Any] = response.json()
    assert answer["status"] == "completed", answer
    assert answer["tool_rounds"] == 2 and answer["tool_invocations"] == 4, answer
    return answer


@pytest.mark.timeout(90)
@pytest.mark.procs
async def test_prometheus_records_rounds_invocations_and_tokens_per_run() -> None:
    tool("prometheus")
    with stack() as hx:
        ports = {proc.name: [port_of(proc)] for proc in hx.procs}
        assert hx.gateway == f"http://127.0.0.1:{ports['gateway'][0]}"
        with local_prometheus(ports) as running:
            url, proc = running.url, running.process
            async with (
                httpx.AsyncClient(base_url=url, timeout=5) as prom,
                httpx.AsyncClient(base_url=hx.gateway, headers=hx.headers(), timeout=60) as http,
            ):
                # Every target scraped before the runs, so the counters' rise is in rate()'s
                # window (a series first seen at its final value has no rate).
                async def all_up() -> bool:
                    return await query(prom, "up") == dict.fromkeys(JOBS, 1.0)

                await eventually(all_up, timeout_s=15, what="every job's target up", interval_s=0.2)

                image = (HERE / MOSAIC.file).read_bytes()
                answers = [await ask(http, image) for _ in range(3)]
                prompt = sum(a["usage"]["prompt_tokens"] for a in answers) / len(answers)
                completion = sum(a["usage"]["completion_tokens"] for a in answers) / len(answers)

                # Only histograms without labels (scraped at 0 before the runs) and gauges:
                # a labelled counter appears at its first use, maybe already at its final
                # value, which leaves rate() nothing to see in a test this short.
                expected = {
                    "hypereyes:run_tool_rounds:avg5m": 2.0,
                    "hypereyes:run_tool_rounds:p50_5m": 1.5,  # interpolated within (1, 2]
                    "hypereyes:run_tool_invocations:avg5m": 4.0,
                    "hypereyes:run_tool_invocations:p95_5m": 3.9,  # within (2, 4]
                    "hypereyes:run_prompt_tokens:avg5m": prompt,
                    "hypereyes:run_completion_tokens:avg5m": completion,
                    "hypereyes:search_inflight_saturation:ratio": 0.0,
                }
                got: dict[str, float | None] = {}

                async def recorded() -> bool:
                    finished = await query(prom, 'hypereyes_runs_total{status="completed"}')
                    for name in expected:
                        got[name] = (await query(prom, name)).get(name)
                    return finished == {"orchestrator": 3.0} and all(
                        got[name] == pytest.approx(value, rel=1e-6, abs=1e-9)
                        for name, value in expected.items()
                    )

                try:
                    await eventually(
                        recorded, timeout_s=20, what="the recording rules", interval_s=0.2
                    )
                except TimeoutError:
                    pytest.fail(f"recorded {got}, expected {expected}\n{proc.log()[-3000:]}")
                duration = await query(prom, "hypereyes:run_duration_seconds:avg5m")
                assert 0 < duration["hypereyes:run_duration_seconds:avg5m"] < 60
