"""The Grafana dashboards are well formed, provisioned, and query only metrics that exist.

Every metric name in every PromQL expression must be one the services export (importing their
metrics modules registers the metrics in prometheus_client's default REGISTRY), a vLLM metric
that the policy simulator does not simulate (VLLM_ONLY_METRICS, each with where it is
documented), or a recording rule of deploy/prometheus/rules/*.yml.
"""

import importlib
import json
import re
from collections.abc import Iterator
from functools import cache
from pathlib import Path
from typing import Any

import pytest
import yaml
from prometheus_client import REGISTRY

ROOT = Path(__file__).parents[2]
GRAFANA = ROOT / "deploy" / "grafana"
DASHBOARDS = GRAFANA / "dashboards"
RULES = ROOT / "deploy" / "prometheus" / "rules"
#: Where the provider reads dashboards inside the Grafana container.
CONTAINER_DASHBOARDS = "/var/lib/grafana/dashboards"

EXPECTED_UIDS = {
    "overview.json": "hypereyes-overview",
    "search.json": "hypereyes-search",
    "policy.json": "hypereyes-policy",
    "loadtest.json": "hypereyes-loadtest",
}

METRICS_MODULES = (
    "hypereyes_gateway.metrics",
    "hypereyes_orchestrator.metrics",
    "hypereyes_search.metrics",
    "hypereyes_policy_sim.metrics",
)

#: vLLM (V1 engine) metrics the dashboards use that policy-sim does not export, as exposed on
#: vLLM's /metrics (a Counter's name gains `_total`), each with where its name is confirmed.
VLLM_ONLY_METRICS: dict[str, str] = {
    "vllm:kv_cache_usage_perc": (
        "Gauge, 0-1. vllm-project/vllm vllm/v1/metrics/loggers.py (PrometheusStatLogger: "
        "replaces the deprecated vllm:gpu_cache_usage_perc); docs.vllm.ai/en/stable/usage/metrics/"
    ),
    "vllm:prefix_cache_queries_total": (
        "Counter vllm:prefix_cache_queries (queried tokens). vllm-project/vllm "
        "vllm/v1/metrics/loggers.py; docs/design/metrics.md (v1 metrics)"
    ),
    "vllm:prefix_cache_hits_total": (
        "Counter vllm:prefix_cache_hits (cached tokens). vllm-project/vllm "
        "vllm/v1/metrics/loggers.py; docs/design/metrics.md (v1 metrics)"
    ),
}

#: What k6 (loadtests/, remote-written as `k6_…`) records that the load-test dashboard
#: queries. tests/integration/test_loadtests.py runs k6 into a real Prometheus and finds
#: each there, but those only a failing or overloaded run records (K6_ON_TROUBLE).
K6_METRICS = frozenset(
    {
        "k6_requests_total",
        "k6_ask_duration_p50",
        "k6_ask_duration_p95",
        "k6_ask_duration_p99",
        "k6_first_event_wait_p95",
        "k6_run_queue_time_p95",
        "k6_run_policy_time_p95",
        "k6_run_tools_time_p95",
        "k6_run_overhead_time_p95",
        "k6_gateway_own_time_p95",
        "k6_failed_rate",
        "k6_refusals_total",
        "k6_server_errors_total",
        "k6_dropped_iterations_total",
        "k6_resumed_streams_total",
        "k6_resume_missing_events_total",
        "k6_resume_duplicated_events_total",
    }
)
K6_ON_TROUBLE = frozenset(
    {"k6_refusals_total", "k6_server_errors_total", "k6_dropped_iterations_total"}
)

#: Units a panel may declare.
UNITS = {"s", "ms", "percentunit", "short", "reqps", "bytes"}
#: Datasource references a panel or target may use.
DATASOURCE_UIDS = {"${datasource}", "$datasource", "prometheus"}

# ---------------------------------------------------------------------------------------------
# A small PromQL tokenizer: enough to tell metric names from everything else.

_TOKEN = re.compile(
    r"""
    (?P<string>"(?:[^"\\]|\\.)*"|'(?:[^'\\]|\\.)*'|`[^`]*`)
  | (?P<comment>\#[^\n]*)
  | (?P<var>\$\{[^}]*\}|\$\w+|\[\[\w+\]\])
  | (?P<number>(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?(?:[a-zA-Z]+\d*)*)
  | (?P<ident>[A-Za-z_:][A-Za-z0-9_:]*)
  | (?P<space>\s+)
  | (?P<op>.)
    """,
    re.VERBOSE,
)


def _words(text: str) -> frozenset[str]:
    return frozenset(text.split())


#: PromQL functions (Prometheus 3), including `start`/`end` of the `@` modifier.
FUNCTIONS = _words(
    """
    abs absent absent_over_time acos acosh asin asinh atan atanh avg_over_time ceil changes
    clamp clamp_max clamp_min cos cosh count_over_time day_of_month day_of_week day_of_year
    days_in_month deg delta deriv double_exponential_smoothing end exp floor histogram_avg
    histogram_count histogram_fraction histogram_quantile histogram_stddev histogram_stdvar
    histogram_sum holt_winters hour idelta increase info irate label_join label_replace
    last_over_time ln log10 log2 mad_over_time max_over_time min_over_time minute month pi
    predict_linear present_over_time quantile_over_time rad rate resets round scalar sgn sin
    sinh sort sort_by_label sort_by_label_desc sort_desc sqrt start stddev_over_time
    stdvar_over_time sum_over_time tan tanh time timestamp vector year
    """
)
AGGREGATIONS = _words(
    """
    avg bottomk count count_values group limit_ratio limitk max min quantile stddev stdvar
    sum topk
    """
)
#: Keywords followed by a parenthesised list of label names.
LABEL_LIST_KEYWORDS = frozenset({"by", "without", "on", "ignoring", "group_left", "group_right"})
KEYWORDS = LABEL_LIST_KEYWORDS | {"offset", "bool", "and", "or", "unless", "atan2", "inf", "nan"}


def _tokens(expr: str) -> list[tuple[str, str]]:
    out = []
    for match in _TOKEN.finditer(expr):
        kind = match.lastgroup
        assert kind is not None
        if kind not in {"string", "comment", "space"}:
            out.append((kind, match.group()))
    return out


def metric_names(expr: str) -> set[str]:
    """The metric names `expr` selects: no functions, keywords, labels, durations or $vars."""
    tokens = _tokens(expr)
    names: set[str] = set()
    braces = brackets = 0
    i = 0
    while i < len(tokens):
        kind, text = tokens[i]
        following = tokens[i + 1][1].lower() if i + 1 < len(tokens) else ""
        if text == "{":
            braces += 1
        elif text == "}":
            braces -= 1
        elif text == "[":
            brackets += 1
        elif text == "]":
            brackets -= 1
        elif kind == "ident" and not braces and not brackets:
            word = text.lower()
            if word in LABEL_LIST_KEYWORDS and following == "(":
                close = next(j for j in range(i + 1, len(tokens)) if tokens[j][1] == ")")
                i = close + 1
                continue
            is_call = following == "(" and word in FUNCTIONS
            is_aggregation = word in AGGREGATIONS and following in {"(", "by", "without"}
            if not (word in KEYWORDS or is_call or is_aggregation):
                names.add(text)
        i += 1
    assert braces == 0 and brackets == 0, f"unbalanced braces or brackets in {expr!r}"
    return names


# ---------------------------------------------------------------------------------------------
# What may be queried.

_SUFFIXES: dict[str, tuple[str, ...]] = {
    "counter": ("_total", "_created"),
    "histogram": ("_bucket", "_sum", "_count", "_created"),
    "gaugehistogram": ("_bucket", "_gsum", "_gcount"),
    "summary": ("", "_sum", "_count", "_created"),
    "info": ("_info",),
}


@cache
def exported_names() -> frozenset[str]:
    """Every series name the services expose, as Prometheus scrapes it."""
    for module in METRICS_MODULES:
        importlib.import_module(module)
    names: set[str] = set()
    for family in REGISTRY.collect():
        names.update(sample.name for sample in family.samples)
        names.update(family.name + suffix for suffix in _SUFFIXES.get(family.type, ("",)))
    return frozenset(names)


@cache
def recorded_names() -> frozenset[str]:
    """The recording rules of deploy/prometheus/rules/*.yml, if that folder exists."""
    names: set[str] = set()
    for path in sorted([*RULES.glob("*.yml"), *RULES.glob("*.yaml")]):
        document = yaml.safe_load(path.read_text()) or {}
        for group in document.get("groups") or []:
            for rule in group.get("rules") or []:
                if "record" in rule:
                    names.add(rule["record"])
    return frozenset(names)


def known_names() -> frozenset[str]:
    return exported_names() | VLLM_ONLY_METRICS.keys() | recorded_names() | K6_METRICS


def unknown_names(expr: str) -> set[str]:
    return metric_names(expr) - known_names()


# ---------------------------------------------------------------------------------------------
# The dashboards.


def _load(path: Path) -> dict[str, Any]:
    dashboard: dict[str, Any] = json.loads(path.read_text())
    return dashboard


DASHBOARD_FILES = sorted(DASHBOARDS.glob("*.json"))


def panels(dashboard: dict[str, Any]) -> Iterator[dict[str, Any]]:
    """Every panel, those inside (collapsed) rows included, rows themselves excluded."""
    for panel in dashboard.get("panels", []):
        if panel.get("type") == "row":
            yield from panel.get("panels", [])
        else:
            yield panel


def exprs(dashboard: dict[str, Any]) -> Iterator[tuple[str, str]]:
    for panel in panels(dashboard):
        for target in panel.get("targets", []):
            yield panel["title"], target.get("expr", "")


def variables(dashboard: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {v["name"]: v for v in dashboard.get("templating", {}).get("list", [])}


def test_the_dashboards_have_stable_unique_uids() -> None:
    assert {path.name for path in DASHBOARD_FILES} == set(EXPECTED_UIDS)
    uids = [_load(path)["uid"] for path in DASHBOARD_FILES]
    assert len(uids) == len(set(uids))
    for path in DASHBOARD_FILES:
        assert _load(path)["uid"] == EXPECTED_UIDS[path.name]


def _check_datasource(ref: Any, where: str) -> None:
    assert isinstance(ref, dict), f"{where}: datasource must be a {{type, uid}} reference"
    assert ref.get("type") == "prometheus", where
    assert ref.get("uid") in DATASOURCE_UIDS, f"{where}: datasource uid {ref.get('uid')!r}"


@pytest.mark.parametrize("path", DASHBOARD_FILES, ids=lambda p: p.name)
def test_dashboard_structure(path: Path) -> None:
    dashboard = _load(path)
    assert dashboard["schemaVersion"] >= 39
    assert dashboard.get("title")
    datasource = variables(dashboard).get("datasource")
    assert datasource is not None, "the `datasource` variable the panels refer to"
    assert datasource["type"] == "datasource"
    assert datasource["query"] == "prometheus"
    all_panels = list(panels(dashboard))
    assert all_panels
    ids = [panel["id"] for panel in all_panels]
    assert len(ids) == len(set(ids)), "panel ids are unique"
    for panel in all_panels:
        title = panel.get("title", "")
        assert title.strip(), f"panel {panel.get('id')} has no title"
        assert len(panel.get("description", "")) >= 40, f"{title}: say what it means"
        assert {"x", "y", "w", "h"} <= panel.get("gridPos", {}).keys(), title
        _check_datasource(panel.get("datasource"), title)
        unit = panel.get("fieldConfig", {}).get("defaults", {}).get("unit")
        assert unit in UNITS, f"{title}: unit {unit!r}"
        targets = panel.get("targets", [])
        assert targets, f"{title} has no target"
        ref_ids = [target.get("refId") for target in targets]
        assert len(ref_ids) == len(set(ref_ids)), title
        for target in targets:
            assert target.get("expr", "").strip(), f"{title}: a target without expr"
            if "datasource" in target:
                _check_datasource(target["datasource"], title)


@pytest.mark.parametrize("path", DASHBOARD_FILES, ids=lambda p: p.name)
def test_every_queried_metric_exists(path: Path) -> None:
    unknown = {}
    for title, expr in exprs(_load(path)):
        assert metric_names(expr), f"{title}: no metric found in {expr!r}"
        if missing := unknown_names(expr):
            unknown[title] = sorted(missing)
    assert not unknown, f"metrics nobody exports: {unknown}"


#: What each dashboard must cover (from the operations issue).
REQUIRED = {
    "loadtest.json": K6_METRICS
    | {
        "hypereyes_gateway_requests_total",
        "hypereyes_run_tool_rounds_sum",
        "hypereyes_search_inflight_requests",
        "hypereyes_run_queue_backlog",
        "hypereyes_turn_policy_duration_seconds_bucket",
        "vllm:num_requests_running",
        "process_cpu_seconds_total",
        "process_resident_memory_bytes",
    },
    "overview.json": {
        "hypereyes_runs_total",
        "hypereyes_run_duration_seconds_bucket",
        "hypereyes_run_tool_rounds_bucket",
        "hypereyes_run_tool_rounds_sum",
        "hypereyes_run_tool_invocations_bucket",
        "hypereyes_run_tool_invocations_sum",
        "hypereyes_run_prompt_tokens_sum",
        "hypereyes_run_completion_tokens_sum",
        "hypereyes_run_queue_wait_seconds_bucket",
        "hypereyes_run_queue_backlog",
        "hypereyes_run_queue_pending",
        "hypereyes_runs_active",
        "hypereyes_gateway_requests_total",
        "hypereyes_gateway_rejections_total",
    },
    "search.json": {
        "hypereyes_search_inflight_requests",
        "hypereyes_search_queue_wait_seconds_bucket",
        "hypereyes_search_cache_hits_total",
        "hypereyes_search_cache_misses_total",
        "hypereyes_search_upstream_duration_seconds_bucket",
        "hypereyes_search_batches_total",
        "hypereyes_search_breaker_open",
    },
    "policy.json": {
        "vllm:time_to_first_token_seconds_bucket",
        "vllm:inter_token_latency_seconds_bucket",
        "vllm:num_requests_running",
        "vllm:num_requests_waiting",
        "vllm:kv_cache_usage_perc",
        "vllm:prefix_cache_hits_total",
        "vllm:prefix_cache_queries_total",
        "vllm:prompt_tokens_total",
        "vllm:generation_tokens_total",
        "hypereyes_turn_policy_duration_seconds_bucket",
    },
}


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_dashboard_covers_its_metrics(name: str) -> None:
    used = set().union(*(metric_names(expr) for _, expr in exprs(_load(DASHBOARDS / name))))
    assert REQUIRED[name] <= used, sorted(REQUIRED[name] - used)


def test_cas_cost_panel_weights_invocations_by_a_variable() -> None:
    overview = _load(DASHBOARDS / "overview.json")
    weight = variables(overview)["invocation_cost_tokens"]
    assert weight["current"]["value"] == "1000"
    (panel,) = (p for p in panels(overview) if p["title"].startswith("CAS-style cost"))
    assert "invocation_cost_tokens" in panel["description"]
    assert "1000" in panel["description"]
    (target,) = panel["targets"]
    expr = target["expr"]
    assert "$invocation_cost_tokens" in expr
    assert {
        "hypereyes_run_prompt_tokens_sum",
        "hypereyes_run_completion_tokens_sum",
        "hypereyes_run_tool_invocations_sum",
    } <= metric_names(expr)


def test_search_inflight_panel_draws_the_cap_of_64() -> None:
    search = _load(DASHBOARDS / "search.json")
    (panel,) = (
        p
        for p in panels(search)
        if any("hypereyes_search_inflight_requests" in t["expr"] for t in p["targets"])
    )
    defaults = panel["fieldConfig"]["defaults"]
    assert 64 in [step["value"] for step in defaults["thresholds"]["steps"]]
    assert "line" in defaults["custom"]["thresholdsStyle"]["mode"]


def test_vllm_only_names_are_really_not_exported_by_the_simulator() -> None:
    for name in VLLM_ONLY_METRICS:
        assert name.startswith("vllm:")
        assert name not in exported_names(), f"{name}: policy-sim exports it, drop it here"
    used = set().union(*(metric_names(e) for p in DASHBOARD_FILES for _, e in exprs(_load(p))))
    assert VLLM_ONLY_METRICS.keys() <= used, "the constant lists only names a dashboard uses"


# ---------------------------------------------------------------------------------------------
# The extractor itself.


@pytest.mark.parametrize(
    ("expr", "expected"),
    [
        (
            'sum by (model_name) (vllm:num_requests_running{model_name="hypereyes-30b"})',
            {"vllm:num_requests_running"},
        ),
        (
            'sum(rate(hypereyes_runs_total{status=~"fail.*|timeout"}[$__rate_interval]))'
            " / ignoring (status) group_left sum(rate(hypereyes_runs_total[5m] offset 1h))",
            {"hypereyes_runs_total"},
        ),
        (
            "histogram_quantile(0.95, sum(rate(hypereyes_run_duration_seconds_bucket[5m]))"
            " by (le))",
            {"hypereyes_run_duration_seconds_bucket"},
        ),
        (
            'label_replace(hypereyes_runs_active, "dst", "rate($1)", "src", "(.*)")'
            " > bool 0 and on (instance) up",
            {"hypereyes_runs_active", "up"},
        ),
        (
            "max_over_time(sum without (instance) (hypereyes_search_inflight_requests)[1h:5m])"
            " * 1e3 + ${invocation_cost_tokens} - Inf",
            {"hypereyes_search_inflight_requests"},
        ),
        (
            "$invocation_cost_tokens * hypereyes_made_up_metric_total",
            {"hypereyes_made_up_metric_total"},
        ),
    ],
)
def test_extractor_finds_metric_names_and_nothing_else(expr: str, expected: set[str]) -> None:
    assert metric_names(expr) == expected


def test_extractor_flags_a_made_up_name_and_knows_the_real_ones() -> None:
    assert not unknown_names("sum(rate(hypereyes_runs_total[5m]))")
    assert not unknown_names("sum(vllm:num_requests_running)")
    assert not unknown_names("rate(vllm:prompt_tokens_total[5m])")
    assert unknown_names("sum(rate(hypereyes_made_up_metric_total[5m]))") == {
        "hypereyes_made_up_metric_total"
    }
    # A counter is scraped with `_total`; its bare name is not a series.
    assert unknown_names("rate(hypereyes_runs[5m])") == {"hypereyes_runs"}
    assert unknown_names("vllm:num_requests_runing") == {"vllm:num_requests_runing"}


# ---------------------------------------------------------------------------------------------
# Provisioning.


def test_datasource_provisioning_points_at_prometheus() -> None:
    document = yaml.safe_load((GRAFANA / "provisioning/datasources/prometheus.yml").read_text())
    assert document["apiVersion"] == 1
    (source,) = document["datasources"]
    assert source["uid"] == "prometheus"
    assert source["type"] == "prometheus"
    assert source["url"] == "http://prometheus:9090"
    assert source["access"] == "proxy"


class _ComposeLoader(yaml.SafeLoader):
    """YAML as Compose reads it: its merge tags (`!reset`, `!override`, in override files)
    carry the value they tag."""


def _untagged(loader: yaml.SafeLoader, node: yaml.Node) -> object:
    if isinstance(node, yaml.MappingNode):
        return loader.construct_mapping(node, deep=True)
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    return loader.construct_scalar(node)  # type: ignore[arg-type]


for _tag in ("!reset", "!override"):
    _ComposeLoader.add_constructor(_tag, _untagged)


def test_dashboard_provisioning_reads_the_dashboards_folder() -> None:
    document = yaml.safe_load((GRAFANA / "provisioning/dashboards/hypereyes.yml").read_text())
    assert document["apiVersion"] == 1
    (provider,) = document["providers"]
    assert provider["type"] == "file"
    assert provider["options"]["path"] == CONTAINER_DASHBOARDS
    # Wherever a compose file runs Grafana, it mounts this folder at that path and the
    # provisioning folder where Grafana looks for it.
    composes = [*ROOT.glob("docker-compose*.y*ml"), *ROOT.glob("deploy/**/*compose*.y*ml")]
    for compose in composes:
        document = yaml.load(compose.read_text(), Loader=_ComposeLoader)
        services = (document or {}).get("services") or {}
        for name, service in services.items():
            mounts = {}
            for volume in service.get("volumes") or []:
                if isinstance(volume, str) and ":" in volume:
                    source, target = volume.split(":")[:2]
                    if source.startswith((".", "/")):  # a path, not a named volume
                        mounts[(compose.parent / source).resolve()] = target.rstrip("/")
            if "grafana" in str(service.get("image", "")):
                assert mounts.get(DASHBOARDS.resolve()) == CONTAINER_DASHBOARDS, name
                provisioning = (GRAFANA / "provisioning").resolve()
                assert mounts.get(provisioning) == "/etc/grafana/provisioning", name
            if DASHBOARDS.resolve() in mounts:
                assert mounts[DASHBOARDS.resolve()] == CONTAINER_DASHBOARDS, f"{compose}: {name}"
