"""docker-compose.yml, .env.example and the OpenTelemetry collector's config hang together.

Read as YAML and checked against the repository, with no engine: Dockerfiles, mounted
paths, the variables .env.example lists, the services' own settings (each service's
environment, interpolated from .env.example, is accepted by its settings class) and the
routes its health check calls. A real Compose reads and runs it in the container tier
(tests/containers/test_compose.py).
"""

import os
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
import yaml
from pydantic_settings import BaseSettings

from hypereyes_gateway.settings import GatewaySettings
from hypereyes_orchestrator.settings import OrchestratorSettings
from hypereyes_policy_sim.settings import SimSettings
from hypereyes_search.settings import SearchSettings
from tests.routes import serves

ROOT = Path(__file__).parents[2]
COMPOSE_FILE = ROOT / "docker-compose.yml"
ENV_EXAMPLE = ROOT / ".env.example"
COLLECTOR_FILE = ROOT / "deploy" / "otel" / "collector.yaml"


@dataclass(frozen=True)
class Ours:
    """One of our services: its package, settings class, app module and health route."""

    package: str
    settings: type[BaseSettings]
    app_module: str
    health_path: str


OURS = {
    "gateway": Ours("hypereyes-gateway", GatewaySettings, "hypereyes_gateway.app", "/readyz"),
    "orchestrator": Ours(
        "hypereyes-orchestrator",
        OrchestratorSettings,
        "hypereyes_orchestrator.app",
        "/readyz",
    ),
    "search-adapter": Ours("hypereyes-search", SearchSettings, "hypereyes_search.app", "/readyz"),
    "policy-sim": Ours("hypereyes-policy-sim", SimSettings, "hypereyes_policy_sim.app", "/health"),
}
# What the images we don't build listen on inside the network.
REDIS_URL = "redis://hypereyes:not-a-secret-password@redis:6379/0"
THEIR_PORTS = {"redis": {6379}, "otel-collector": {4317, 4318}, "jaeger": {4317, 4318, 16686}}
PROFILED = {"policy-sim": ["sim"], "vllm": ["gpu"]}
# Read by docker compose itself, not interpolated into the file.
COMPOSE_OWN_VARIABLES = {"COMPOSE_PROFILES"}
SECRET_NAME = re.compile(r"KEY|SECRET|PASSWORD|TOKEN|CREDENTIAL", re.IGNORECASE)
# `$$` is a literal dollar; `${NAME}`, `${NAME:-default}`, `${NAME-default}`, `${NAME:?err}`…
INTERPOLATION = re.compile(
    r"\$\$|\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?+])(?P<arg>[^}]*))?\}"
)
BARE_VARIABLE = re.compile(r"(?<!\$)\$(?!\$)(?!\{)")
IMAGE_TAG = re.compile(r"^[\w./-]+:(?P<tag>v?\d+(?:\.\d+)*(?:-[\w.]+)?)$")


def _compose() -> dict[str, Any]:
    data = yaml.safe_load(COMPOSE_FILE.read_text())
    assert isinstance(data, dict)
    return data


def _services() -> dict[str, dict[str, Any]]:
    services = _compose()["services"]
    assert isinstance(services, dict)
    return services


def _env_example() -> tuple[dict[str, str], set[str]]:
    """The variables .env.example sets, and every one it lists (commented-out ones too)."""
    values: dict[str, str] = {}
    listed: set[str] = set()
    for line in ENV_EXAMPLE.read_text().splitlines():
        match = re.match(r"^(#\s*)?([A-Z][A-Z0-9_]*)=(.*)$", line)
        if match is None:
            continue
        listed.add(match.group(2))
        if match.group(1) is None:
            values[match.group(2)] = match.group(3)
    return values, listed


def _strings(node: Any) -> Iterator[str]:
    if isinstance(node, str):
        yield node
    elif isinstance(node, dict):
        for key, value in node.items():
            yield str(key)
            yield from _strings(value)
    elif isinstance(node, list):
        for item in node:
            yield from _strings(item)


def _interpolate(text: str, env: Mapping[str, str]) -> str:
    """Compose's interpolation of one string (no nesting: the tests check there is none)."""

    def replace(match: re.Match[str]) -> str:
        if match.group(0) == "$$":
            return "$"
        name, op, arg = match.group("name"), match.group("op"), match.group("arg")
        value = env.get(name)
        empty = value is None or (value == "" and op is not None and op.startswith(":"))
        if op in {":-", "-"}:
            return arg if empty else str(value)
        if op in {":?", "?"}:
            if empty:
                raise KeyError(f"{name}: {arg}")
            return str(value)
        if op in {":+", "+"}:
            return "" if empty else arg
        return value or ""

    return INTERPOLATION.sub(replace, text)


def _environment(service: dict[str, Any]) -> dict[str, str | None]:
    """A service's `environment` as a mapping (None: passed through from the environment)."""
    raw = service.get("environment", {})
    if isinstance(raw, list):
        pairs = [item.split("=", 1) if "=" in item else [item, None] for item in raw]
        return {k: v for k, v in pairs}
    return {k: None if v is None else str(v) for k, v in raw.items()}


def _resolved_environment(service: dict[str, Any], env: Mapping[str, str]) -> dict[str, str]:
    """What the container's environment would be, with `env` as the shell and .env."""
    out: dict[str, str] = {}
    for name, value in _environment(service).items():
        if value is None:
            if name in env:
                out[name] = env[name]
        else:
            out[name] = _interpolate(value, env)
    return out


def _container_ports(service: dict[str, Any], env: Mapping[str, str]) -> set[int]:
    ports = {int(str(p)) for p in service.get("expose", [])}
    for spec in service.get("ports", []):
        ports.add(int(_interpolate(str(spec), env).rsplit(":", 1)[-1].split("/")[0]))
    return ports


def _published_ports(service: dict[str, Any], env: Mapping[str, str]) -> list[tuple[str, int]]:
    published = []
    for spec in service.get("ports", []):
        parts = _interpolate(str(spec), env).split(":")
        assert len(parts) == 3, f"publish as ADDRESS:HOST_PORT:CONTAINER_PORT, not {spec!r}"
        published.append((parts[0], int(parts[1])))
    return published


def _default_port(settings: type[BaseSettings]) -> int:
    port = settings.model_fields["PORT"].default
    assert isinstance(port, int)
    return port


def _example_env(**overrides: str) -> dict[str, str]:
    """.env.example's values, with the required secrets a user has to fill in filled in."""
    values, _ = _env_example()
    values.update(
        {
            "HYPEREYES_API_KEYS": "0" * 64,
            "GRAFANA_ADMIN_PASSWORD": "not-a-secret",
            "HYPEREYES_SERVICE_TOKEN": "not-a-secret-service-token",
            "REDIS_PASSWORD": "not-a-secret-password",
        }
    )
    values.update(overrides)
    return values


def test_the_file_has_the_expected_shape_and_services() -> None:
    compose = _compose()
    assert set(compose) <= {"name", "services", "volumes", "networks", "x-python-service"}
    assert set(compose["services"]) == {
        "redis",
        "gateway",
        "orchestrator",
        "search-adapter",
        "policy-sim",
        "vllm",
        "prometheus",
        "grafana",
        "otel-collector",
        "jaeger",
    }


def test_every_service_has_a_pinned_image_or_builds_from_its_dockerfile() -> None:
    for name, service in _services().items():
        assert ("image" in service) != ("build" in service), name
        if "build" in service:
            assert service["build"]["context"] == ".", name
            dockerfile = service["build"]["dockerfile"]
            assert (ROOT / dockerfile).is_file(), f"{name}: {dockerfile} is missing"
            assert service["build"]["args"]["PACKAGE"] == OURS[name].package
        else:
            match = IMAGE_TAG.match(service["image"])
            assert match is not None, f"{name}: pin {service['image']} to a version tag"
    assert set(OURS) == {n for n, s in _services().items() if "build" in s}
    assert _services()["redis"]["image"].startswith("redis:7")


def test_every_variable_the_file_reads_is_listed_in_env_example_and_none_is_stale() -> None:
    used: set[str] = set()
    for text in _strings(_compose()):
        assert BARE_VARIABLE.search(INTERPOLATION.sub("", text)) is None, f"$NAME in {text!r}"
        for match in INTERPOLATION.finditer(text):
            assert "$" not in (match.group("arg") or ""), f"nested: {match.group(0)}"
            if match.group("name"):
                used.add(match.group("name"))
    # Passed through by name (`NAME:` with no value): also read from the environment.
    for service in _services().values():
        used |= {k for k, v in _environment(service).items() if v is None}
    _, listed = _env_example()
    assert used - listed == set(), "add these to .env.example"
    assert listed - used - COMPOSE_OWN_VARIABLES == set(), "not read by docker-compose.yml"


def test_env_example_sets_no_secret_and_enables_the_simulator() -> None:
    values, listed = _env_example()
    assert values["COMPOSE_PROFILES"] == "sim"
    for name in listed:
        if SECRET_NAME.search(name):
            assert values.get(name, "") == "", f".env.example must not hold a value of {name}"
    assert "--profile gpu" in ENV_EXAMPLE.read_text()


def test_no_secret_is_written_in_the_file() -> None:
    for name, service in _services().items():
        for variable, value in _environment(service).items():
            if not SECRET_NAME.search(variable) or value is None:
                continue
            # Nothing but one `${NAME…}` from the environment, with no default value.
            match = INTERPOLATION.fullmatch(value)
            assert match is not None, f"{name}: {variable} has a literal value"
            assert match.group("op") in {None, ":?", "?"}, f"{name}: {variable} has a default"
    keys = _environment(_services()["gateway"])["HYPEREYES_API_KEYS"]
    assert keys is not None and keys.startswith("${HYPEREYES_API_KEYS:?")
    assert "SERPAPI_API_KEY" in _environment(_services()["search-adapter"])


@pytest.fixture
def clean_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """No setting of ours from the test process's own environment."""
    fields = {f.upper() for ours in OURS.values() for f in ours.settings.model_fields}
    for name in list(os.environ):
        if name.upper() in fields:
            monkeypatch.delenv(name)


@pytest.mark.usefixtures("clean_environment")
def test_each_services_environment_is_accepted_by_its_settings() -> None:
    for policy_url in ("", "http://vllm:8000/v1"):
        env = _example_env(POLICY_URL=policy_url)
        for name, ours in OURS.items():
            resolved = _resolved_environment(_services()[name], env)
            settings = ours.settings(**resolved)  # type: ignore[arg-type]
            assert getattr(settings, "PORT", None) == _default_port(ours.settings)
        orchestrator = _resolved_environment(_services()["orchestrator"], env)
        assert orchestrator["POLICY_URL"] == (policy_url or "http://policy-sim:8000/v1")
    # policy-sim serves the model name the orchestrator asks for, whatever POLICY_MODEL is.
    for model in ("", "other"):
        env = _example_env(POLICY_MODEL=model)
        sim = SimSettings(**_resolved_environment(_services()["policy-sim"], env))  # type: ignore[arg-type]
        asked = _resolved_environment(_services()["orchestrator"], env)["POLICY_MODEL"]
        assert sim.SIM_SERVED_MODEL == asked == (model or OrchestratorSettings().POLICY_MODEL)
    # Optional secrets stay unset unless .env sets them: an empty key would be refused.
    search = _resolved_environment(_services()["search-adapter"], _example_env())
    assert "SERPAPI_API_KEY" not in search
    assert SearchSettings(**search).backend == "local"  # type: ignore[arg-type]
    with_key = _resolved_environment(
        _services()["search-adapter"], _example_env(SERPAPI_API_KEY="k")
    )
    assert SearchSettings(**with_key).backend == "serpapi"  # type: ignore[arg-type]
    with pytest.raises(KeyError, match="HYPEREYES_API_KEYS"):
        _resolved_environment(_services()["gateway"], _example_env(HYPEREYES_API_KEYS=""))


def test_service_urls_name_a_service_and_its_port() -> None:
    services = _services()
    env = _example_env()
    expected = {
        ("gateway", "REDIS_URL"): REDIS_URL,
        ("orchestrator", "REDIS_URL"): REDIS_URL,
        ("search-adapter", "REDIS_URL"): REDIS_URL,
        ("orchestrator", "POLICY_URL"): "http://policy-sim:8000/v1",
        ("orchestrator", "SEARCH_URL"): "http://search-adapter:8090",
    }
    for (name, variable), value in expected.items():
        assert _resolved_environment(services[name], env)[variable] == value
    for name, service in services.items():
        for variable, value in _resolved_environment(service, env).items():
            if not re.match(r"^(redis|https?)://", value):
                continue
            url = urlsplit(value)
            assert url.hostname in services, f"{name}: {variable} names no service"
            ports = THEIR_PORTS.get(url.hostname) or _container_ports(services[url.hostname], env)
            assert url.port in ports, f"{name}: {variable} names no port of {url.hostname}"
    for name in ("gateway", "orchestrator", "search-adapter", "policy-sim"):
        otel = _environment(services[name])["OTEL_EXPORTER_OTLP_ENDPOINT"]
        assert otel == "http://otel-collector:4318"


def test_our_ports_match_the_services_defaults_and_are_not_set_otherwise() -> None:
    env = _example_env()
    for name, ours in OURS.items():
        service = _services()[name]
        ports = {_default_port(ours.settings)}
        if name == "search-adapter":  # and its public listener's
            ports.add(SearchSettings.model_fields["SEARCH_PUBLIC_PORT"].default)
        assert _container_ports(service, env) == ports, name
        assert "PORT" not in _environment(service), f"{name}: the Dockerfile sets PORT"


def test_published_ports_are_unique_and_bound_to_the_configured_address() -> None:
    env = _example_env()
    seen: dict[int, str] = {}
    for name, service in _services().items():
        for address, port in _published_ports(service, env):
            assert address == "127.0.0.1", f"{name}: publish on ${{BIND_ADDRESS}}"
            assert port not in seen, f"{name} and {seen.get(port)} both publish {port}"
            seen[port] = name
    assert seen == {
        8080: "gateway",
        8089: "search-adapter",  # its public listener: signed images only
        9090: "prometheus",
        3000: "grafana",
        4317: "otel-collector",
        4318: "otel-collector",
        16686: "jaeger",
    }
    # Only the gateway and the public listener may face the outside (BIND_ADDRESS); the
    # operator's tools stay on this machine; the internal APIs are not published at all.
    outside = {
        name
        for name, service in _services().items()
        for spec in service.get("ports", [])
        if str(spec).startswith("${BIND_ADDRESS:-127.0.0.1}:")
    }
    assert outside == {"gateway", "search-adapter"}
    assert [str(p) for p in _services()["search-adapter"]["ports"]] == [
        "${BIND_ADDRESS:-127.0.0.1}:8089:8089"
    ]
    public = SearchSettings.model_fields["SEARCH_PUBLIC_PORT"].default
    assert public == 8089


def test_profiles_sim_and_gpu_hold_the_policy_servers_only() -> None:
    for name, service in _services().items():
        assert service.get("profiles") == PROFILED.get(name), name


def test_depends_on_targets_exist_and_are_started_in_the_same_profiles() -> None:
    services = _services()
    for name, service in services.items():
        depends = service.get("depends_on", {})
        assert isinstance(depends, dict), f"{name}: depends_on with conditions"
        for target, spec in depends.items():
            assert target in services, f"{name} depends on unknown {target}"
            assert spec["condition"] in {"service_healthy", "service_started"}
            if spec["condition"] == "service_healthy":
                assert "healthcheck" in services[target], f"{target} has no health check"
            mine = set(service.get("profiles", []))
            theirs = set(services[target].get("profiles", []))
            # A target that may be off when this service runs must not be required.
            if theirs and not (mine and mine <= theirs):
                assert spec.get("required") is False, f"{name} requires profiled {target}"
    orchestrator = services["orchestrator"]["depends_on"]
    assert orchestrator["redis"]["condition"] == "service_healthy"
    assert orchestrator["search-adapter"]["condition"] == "service_healthy"
    assert {"policy-sim", "vllm"} <= set(orchestrator)


def test_volumes_are_declared_and_bind_mounts_exist() -> None:
    declared = set(_compose().get("volumes") or {})
    used: set[str] = set()
    for name, service in _services().items():
        for volume in service.get("volumes", []):
            assert isinstance(volume, str), f"{name}: short volume syntax"
            source, target, *mode = volume.split(":")
            assert target.startswith("/"), (name, volume)
            if source.startswith((".", "/")):
                assert source.startswith("./"), f"{name}: bind mounts are repository paths"
                assert (ROOT / source).exists(), f"{name}: {source} does not exist"
                assert mode == ["ro"], f"{name}: mount {source} read-only"
            else:
                assert source in declared, f"{name}: volume {source} is not declared"
                used.add(source)
    assert used == declared
    assert {"prometheus-data", "grafana-data"} <= declared


def test_every_service_restarts_has_limits_and_ours_have_health_checks() -> None:
    for name, service in _services().items():
        assert service.get("restart") == "unless-stopped", name
        assert "container_name" not in service, name
        limits = service["deploy"]["resources"]["limits"]
        assert "memory" in limits, name
        if name in OURS:
            assert "cpus" in limits, name
    for name, ours in OURS.items():
        test = _services()[name]["healthcheck"]["test"]
        assert test[:3] == ["CMD", "python", "-c"], name
        # The port the container listens on, PORT, whatever it is set to (hostnet override).
        url = f"http://127.0.0.1:{{os.environ['PORT']}}{ours.health_path}"
        assert f'"{url}"' in test[3], name
        assert serves(ours.app_module, ours.health_path), f"{name} serves no {ours.health_path}"
        # The image's own HEALTHCHECK (the Dockerfile's HEALTH, /healthz unless set).
        args = _services()[name]["build"]["args"]
        assert int(args["PORT"]) == _default_port(ours.settings), name
        public = SearchSettings.model_fields["SEARCH_PUBLIC_PORT"].default
        assert args.get("PUBLIC_PORT") == (str(public) if name == "search-adapter" else None)
        liveness = args.get("HEALTH", "/healthz")
        assert serves(ours.app_module, liveness), f"{name} serves no {liveness}"
    orchestrator = _services()["orchestrator"]
    replicas = _interpolate(str(orchestrator["deploy"]["replicas"]), _example_env())
    assert replicas == _example_env()["ORCHESTRATOR_REPLICAS"] == "2"
    assert "ports" not in orchestrator, "replicas cannot publish one host port"


def test_vllm_runs_the_shared_serve_script_on_a_gpu() -> None:
    vllm = _services()["vllm"]
    assert vllm["image"].startswith("vllm/vllm-openai:v")
    assert "./deploy/vllm:/deploy/vllm:ro" in vllm["volumes"]
    assert (ROOT / "deploy" / "vllm" / "serve.sh").is_file()
    assert vllm["entrypoint"] == ["/bin/bash", "/deploy/vllm/serve.sh"]
    environment = _environment(vllm)
    for variable in (
        "HYPEREYES_MODEL",
        "SERVED_MODEL_NAME",
        "TENSOR_PARALLEL_SIZE",
        "OTEL_EXPORTER_OTLP_TRACES_ENDPOINT",
    ):
        assert variable in environment, variable
    assert environment["HYPEREYES_MODEL"] == "${HYPEREYES_MODEL:-}"
    # vLLM exports spans over OTLP/gRPC.
    assert environment["OTEL_EXPORTER_OTLP_TRACES_ENDPOINT"] == "http://otel-collector:4317"
    (device,) = vllm["deploy"]["resources"]["reservations"]["devices"]
    assert device["driver"] == "nvidia"
    assert device["capabilities"] == ["gpu"]
    assert "/health" in vllm["healthcheck"]["test"][-1]
    # The default served name is the one POLICY_MODEL is told to use for the gpu profile.
    served = _interpolate(environment["SERVED_MODEL_NAME"] or "", {})
    assert f"POLICY_MODEL={served}" in COMPOSE_FILE.read_text()
    assert f"SERVED_MODEL_NAME:-{served}" in (ROOT / "deploy/vllm/serve.sh").read_text()


def test_observability_services_mount_their_configuration() -> None:
    services = _services()
    prometheus = services["prometheus"]
    assert "./deploy/prometheus:/etc/prometheus:ro" in prometheus["volumes"]
    assert "--config.file=/etc/prometheus/prometheus.yml" in prometheus["command"]
    assert (ROOT / "deploy/prometheus/prometheus.yml").is_file()
    grafana = services["grafana"]
    assert "./deploy/grafana/provisioning:/etc/grafana/provisioning:ro" in grafana["volumes"]
    assert "./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro" in grafana["volumes"]
    collector = services["otel-collector"]
    mount = "./deploy/otel/collector.yaml:/etc/otelcol-contrib/config.yaml:ro"
    assert mount in collector["volumes"]
    assert collector["command"] == ["--config=/etc/otelcol-contrib/config.yaml"]
    assert services["jaeger"]["image"].startswith(("jaegertracing/jaeger:2", "jaegertracing/all"))


def test_collector_receives_otlp_and_exports_traces_to_jaeger() -> None:
    config = yaml.safe_load(COLLECTOR_FILE.read_text())
    protocols = config["receivers"]["otlp"]["protocols"]
    assert protocols["grpc"]["endpoint"] == "0.0.0.0:4317"
    assert protocols["http"]["endpoint"] == "0.0.0.0:4318"
    jaeger = config["exporters"]["otlp/jaeger"]
    assert jaeger == {"endpoint": "jaeger:4317", "tls": {"insecure": True}}
    assert "debug" in config["exporters"]
    traces = config["service"]["pipelines"]["traces"]
    assert traces["receivers"] == ["otlp"]
    assert traces["processors"][0] == "memory_limiter", "the memory limiter goes first"
    assert "batch" in traces["processors"]
    assert set(traces["exporters"]) == {"otlp/jaeger", "debug"}
    for kind in ("receivers", "processors", "exporters"):
        for pipeline in config["service"]["pipelines"].values():
            assert set(pipeline[kind]) <= set(config[kind]), kind
    assert set(config["service"].get("extensions", [])) <= set(config.get("extensions", {}))
    limiter = config["processors"]["memory_limiter"]
    limit = _services()["otel-collector"]["deploy"]["resources"]["limits"]["memory"]
    assert limiter["limit_mib"] < int(str(limit).removesuffix("m"))


def test_internal_apis_and_redis_demand_credentials_from_env() -> None:
    """The service token on every service that requires or sends it; Redis lets in its ACL
    user alone, whose password every REDIS_URL carries (from .env, never written here)."""
    services = _services()
    for name in ("orchestrator", "search-adapter", "policy-sim", "vllm"):
        token = _environment(services[name])["HYPEREYES_SERVICE_TOKEN"]
        assert token is not None and token.startswith("${HYPEREYES_SERVICE_TOKEN:?"), name
    redis = services["redis"]
    assert redis["entrypoint"] == ["sh", "/deploy/redis/start.sh"]
    assert "./deploy/redis:/deploy/redis:ro" in redis["volumes"]
    assert "--user hypereyes" in " ".join(redis["healthcheck"]["test"])
    start = (ROOT / "deploy/redis/start.sh").read_text()
    assert "user default off" in start and "~hx:*" in start and "-@dangerous" in start
    for name in ("gateway", "orchestrator", "search-adapter"):
        url = _environment(services[name])["REDIS_URL"]
        assert url is not None and url.startswith("redis://hypereyes:${REDIS_PASSWORD:?"), name
