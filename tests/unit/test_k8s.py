"""deploy/k8s: the manifests are valid Kubernetes and agree with each other and the apps.

Built-in kinds are checked against Kubernetes' own JSON schemas (kubernetes-validate,
strict: an unknown field fails); the custom resources (KEDA's ScaledObject, the Prometheus
Operator's ServiceMonitor) field by field. Where kubectl is installed, the kustomize build
itself is checked as well (in the first test).
"""

import copy
import importlib.util
import ipaddress
import os
import re
import shutil
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import kubernetes_validate
import pytest
import yaml
from pydantic_settings import BaseSettings

from hypereyes_gateway.settings import GatewaySettings
from hypereyes_orchestrator.settings import OrchestratorSettings
from hypereyes_orchestrator.store import GROUP, STREAM
from hypereyes_search.settings import SearchSettings
from tests.routes import serves

ROOT = Path(__file__).parents[2]
K8S = ROOT / "deploy" / "k8s"
KUSTOMIZATION = K8S / "kustomization.yaml"
SECRET_EXAMPLE = "secret.example.yaml"
VERSION = "1.31"
BUILTIN_API_VERSIONS = {
    "v1",
    "apps/v1",
    "policy/v1",
    "autoscaling/v1",
    "autoscaling/v2",
    "networking.k8s.io/v1",
}
CUSTOM_KINDS = {
    ("keda.sh/v1alpha1", "ScaledObject"),
    ("keda.sh/v1alpha1", "TriggerAuthentication"),
    ("monitoring.coreos.com/v1", "ServiceMonitor"),
}
SECRET_NAME = re.compile(r"KEY|SECRET|PASSWORD|TOKEN|CREDENTIAL", re.IGNORECASE)

Resource = dict[str, Any]


@dataclass(frozen=True)
class Ours:
    """One of our services: its settings class, app module and image name."""

    settings: type[BaseSettings]
    app_module: str
    image: str


OURS = {
    "gateway": Ours(GatewaySettings, "hypereyes_gateway.app", "hypereyes-gateway"),
    "orchestrator": Ours(
        OrchestratorSettings, "hypereyes_orchestrator.app", "hypereyes-orchestrator"
    ),
    "search-adapter": Ours(SearchSettings, "hypereyes_search.app", "hypereyes-search"),
}
# What a user puts in the Secrets (secret.example.yaml holds placeholders only).
FILLED_SECRETS = {
    "hypereyes-gateway": {"HYPEREYES_API_KEYS": "0" * 64},
    "hypereyes-search": {"SEARCH_URL_SIGNING_KEY": "s" * 32, "SERPAPI_API_KEY": "k"},
    "hypereyes-redis": {"REDIS_URL": "redis://hypereyes:p@redis:6379/0"},
    "hypereyes-service": {"HYPEREYES_SERVICE_TOKEN": "t" * 32},
}


def _load(path: Path) -> list[Resource]:
    docs = [d for d in yaml.safe_load_all(path.read_text()) if d is not None]
    assert all(isinstance(d, dict) for d in docs), path
    return docs


def _kustomization() -> Resource:
    data = yaml.safe_load(KUSTOMIZATION.read_text())
    assert isinstance(data, dict)
    return data


def _files() -> dict[str, list[Resource]]:
    """Every manifest in the folder, by file name (the kustomization aside)."""
    return {p.name: _load(p) for p in sorted(K8S.glob("*.yaml")) if p != KUSTOMIZATION}


def _applied() -> list[Resource]:
    """What kustomization.yaml applies (before kustomize adds the generated ConfigMap)."""
    return [doc for name in _kustomization()["resources"] for doc in _load(K8S / name)]


def _kind(kind: str, resources: list[Resource] | None = None) -> dict[str, Resource]:
    found = [r for r in (_applied() if resources is None else resources) if r["kind"] == kind]
    by_name = {r["metadata"]["name"]: r for r in found}
    assert len(by_name) == len(found), f"two {kind}s of one name"
    return by_name


def _generated_config_maps() -> set[str]:
    return {g["name"] for g in _kustomization().get("configMapGenerator", [])}


def _containers(deployment: Resource) -> list[Resource]:
    containers = deployment["spec"]["template"]["spec"]["containers"]
    assert isinstance(containers, list)
    return containers


def _container(name: str) -> Resource:
    (container,) = _containers(_kind("Deployment")[name])
    return container


def _default_port(settings: type[BaseSettings]) -> int:
    port = settings.model_fields["PORT"].default
    assert isinstance(port, int)
    return port


def _source(module: str) -> str:
    spec = importlib.util.find_spec(module)
    assert spec is not None and spec.origin is not None
    return Path(spec.origin).read_text()


def _selects(selector: dict[str, str], labels: dict[str, str]) -> bool:
    return all(labels.get(k) == v for k, v in selector.items())


def _pods_selected(selector: dict[str, str]) -> list[str]:
    return [
        name
        for name, deployment in _kind("Deployment").items()
        if _selects(selector, deployment["spec"]["template"]["metadata"]["labels"])
    ]


def _validate(resource: Resource) -> None:
    kubernetes_validate.validate(resource, VERSION, strict=True)


def _kubectl_kustomize() -> None:
    """Build the kustomization with kubectl and validate what it makes; where kubectl is."""
    result = subprocess.run(
        ["kubectl", "kustomize", "--load-restrictor", "LoadRestrictionsNone", str(K8S)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    built = [d for d in yaml.safe_load_all(result.stdout) if d]
    for resource in built:
        assert resource["metadata"].get("namespace", "hypereyes") == "hypereyes"
        if resource["apiVersion"] in BUILTIN_API_VERSIONS:
            _validate(resource)
    (serve,) = [r for r in built if r["metadata"]["name"].startswith("vllm-serve-")]
    assert serve["data"]["serve.sh"] == (ROOT / "deploy/vllm/serve.sh").read_text()
    vllm = next(r for r in built if r["kind"] == "Deployment" and r["metadata"]["name"] == "vllm")
    volumes = vllm["spec"]["template"]["spec"]["volumes"]
    assert serve["metadata"]["name"] in {v.get("configMap", {}).get("name") for v in volumes}
    assert len(built) == len(_applied()) + len(_generated_config_maps())


def _kubectl_available() -> bool:
    if shutil.which("kubectl") is None:
        return False
    result = subprocess.run(
        ["kubectl", "version", "--client"], capture_output=True, timeout=30, check=False
    )
    return result.returncode == 0


@pytest.fixture
def clean_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """No setting of ours from the test process's own environment."""
    fields = {f.upper() for ours in OURS.values() for f in ours.settings.model_fields}
    for name in list(os.environ):
        if name.upper() in fields:
            monkeypatch.delenv(name)


@pytest.mark.procs
def test_every_manifest_is_in_the_kustomization_but_the_secret_example() -> None:
    kustomization = _kustomization()
    assert kustomization["apiVersion"] == "kustomize.config.k8s.io/v1beta1"
    assert kustomization["kind"] == "Kustomization"
    assert kustomization["namespace"] == "hypereyes"
    listed = kustomization["resources"]
    assert len(listed) == len(set(listed))
    assert set(listed) == set(_files()) - {SECRET_EXAMPLE}
    for generator in kustomization["configMapGenerator"]:
        for entry in generator["files"]:
            source = entry.split("=", 1)[-1]
            assert (K8S / source).resolve().is_file(), f"{source} is missing"
    assert "--load-restrictor LoadRestrictionsNone" in KUSTOMIZATION.read_text()
    if _kubectl_available():
        _kubectl_kustomize()


def test_builtin_resources_validate_against_the_kubernetes_schemas() -> None:
    checked = 0
    for name, docs in _files().items():
        for resource in docs:
            key = (resource["apiVersion"], resource["kind"])
            if resource["apiVersion"] in BUILTIN_API_VERSIONS:
                _validate(resource)
                checked += 1
            else:
                assert key in CUSTOM_KINDS, f"{name}: {key} is checked by nothing"
    assert checked >= 15


def _set_probe_path_typo(deployment: Resource) -> None:
    _containers(deployment)[0]["livenessProbe"]["httpGet"]["pth"] = "/healthz"


def _set_string_port(deployment: Resource) -> None:
    _containers(deployment)[0]["ports"][0]["containerPort"] = "8080"


def _drop_selector(deployment: Resource) -> None:
    del deployment["spec"]["selector"]


def _unknown_spec_field(deployment: Resource) -> None:
    deployment["spec"]["replica"] = 2


@pytest.mark.parametrize(
    "breakage", [_set_probe_path_typo, _set_string_port, _drop_selector, _unknown_spec_field]
)
def test_a_broken_copy_fails_validation(breakage: Callable[[Resource], None]) -> None:
    deployment = _kind("Deployment")["gateway"]
    _validate(deployment)
    broken = copy.deepcopy(deployment)
    breakage(broken)
    with pytest.raises(kubernetes_validate.ValidationError):
        _validate(broken)


def test_probes_call_routes_the_apps_serve_on_their_ports() -> None:
    for name, ours in OURS.items():
        container = _container(name)
        assert container["image"] == f"{ours.image}:0.1.0"
        port, *others = container["ports"]
        assert port == {"name": "http", "containerPort": _default_port(ours.settings)}, name
        public = SearchSettings.model_fields["SEARCH_PUBLIC_PORT"].default
        expected = [{"name": "public", "containerPort": public}] if name == "search-adapter" else []
        assert others == expected, name
        for probe, path in (("livenessProbe", "/healthz"), ("readinessProbe", "/readyz")):
            assert container[probe]["httpGet"] == {"path": path, "port": "http"}, (name, probe)
            assert serves(ours.app_module, path), f"{ours.app_module} serves no {path}"
        assert "PORT" not in {e["name"] for e in container.get("env", [])}
    vllm = _container("vllm")
    assert vllm["ports"] == [{"name": "http", "containerPort": 8000}]
    for probe in ("startupProbe", "livenessProbe", "readinessProbe"):
        assert vllm[probe]["httpGet"] == {"path": "/health", "port": "http"}


def test_pods_run_unprivileged_with_requests_and_limits() -> None:
    for name, deployment in _kind("Deployment").items():
        pod = deployment["spec"]["template"]["spec"]
        assert pod["automountServiceAccountToken"] is False, name
        security = pod["securityContext"]
        assert security["runAsNonRoot"] is True, name
        # A number: the kubelet refuses runAsNonRoot with a named image user (`nobody`).
        assert isinstance(security["runAsUser"], int) and security["runAsUser"] > 0, name
        assert security["seccompProfile"] == {"type": "RuntimeDefault"}, name
        for container in _containers(deployment):
            context = container["securityContext"]
            assert context["allowPrivilegeEscalation"] is False, name
            assert context["capabilities"] == {"drop": ["ALL"]}, name
            resources = container["resources"]
            assert {"cpu", "memory"} <= set(resources["requests"]), name
            assert "memory" in resources["limits"], name
            if name in OURS:
                assert "cpu" in resources["limits"], name
                assert context["readOnlyRootFilesystem"] is True, name
                tmp = {m["mountPath"]: m["name"] for m in container["volumeMounts"]}["/tmp"]
                (volume,) = [v for v in pod["volumes"] if v["name"] == tmp]
                assert "emptyDir" in volume, name
    for name in OURS:
        assert (
            _kind("Deployment")[name]["spec"]["template"]["spec"]["securityContext"]["runAsUser"]
            == 65534
        ), f"{name}: the image's user nobody"
    assert (
        _kind("Namespace")["hypereyes"]["metadata"]["labels"]["pod-security.kubernetes.io/enforce"]
        == "restricted"
    )


def test_environment_comes_from_config_maps_and_referenced_secrets() -> None:
    config_maps = set(_kind("ConfigMap")) | _generated_config_maps()
    examples = _kind("Secret", _files()[SECRET_EXAMPLE])
    assert _kind("Secret") == {}, "Secrets are referenced, never applied with values"
    for name, deployment in _kind("Deployment").items():
        for container in _containers(deployment):
            sources = container["envFrom"]
            maps = [s["configMapRef"]["name"] for s in sources if "configMapRef" in s]
            secrets = [s["secretRef"] for s in sources if "secretRef" in s]
            assert maps and set(maps) <= config_maps, name
            assert secrets, f"{name} reads no Secret"
            for ref in secrets:
                assert ref["name"] in examples, f"{name}: {ref['name']} is not in the example"
            for variable in container.get("env", []):
                assert not SECRET_NAME.search(variable["name"]) or "value" not in variable
    for name in ("gateway", "search-adapter"):
        refs = [s["secretRef"] for s in _container(name)["envFrom"] if "secretRef" in s]
        assert {"name": f"hypereyes-{name.split('-')[0]}"} in refs, name
    # Every value in the example is a marked placeholder.
    for secret in examples.values():
        assert "data" not in secret
        for key, value in secret["stringData"].items():
            assert value.startswith("REPLACE_ME"), f"{secret['metadata']['name']}: {key}"
    assert "EXAMPLE ONLY" in (K8S / SECRET_EXAMPLE).read_text()


@pytest.mark.usefixtures("clean_environment")
def test_each_services_environment_is_accepted_by_its_settings() -> None:
    config_maps = _kind("ConfigMap")
    for name, ours in OURS.items():
        environment: dict[str, str] = {}
        for source in _container(name)["envFrom"]:
            if "configMapRef" in source:
                environment.update(config_maps[source["configMapRef"]["name"]]["data"])
            elif source["secretRef"]["name"] in FILLED_SECRETS:
                environment.update(FILLED_SECRETS[source["secretRef"]["name"]])
        assert not {"PORT", "HOST"} & set(environment), f"{name}: the image sets them"
        ours.settings(**environment)  # type: ignore[arg-type]
    config = config_maps["hypereyes-config"]["data"]
    assert all(isinstance(v, str) for v in config.values()), "ConfigMap values are strings"


def test_urls_in_the_config_name_services_and_their_ports() -> None:
    config = _kind("ConfigMap")["hypereyes-config"]["data"]
    services = _kind("Service")
    expected = {
        "REDIS_URL": ("redis", 6379),
        "SEARCH_URL": ("search-adapter", 8090),
        "POLICY_URL": ("vllm", 8000),
    }
    for variable, (service, port) in expected.items():
        url = urlsplit(config[variable])
        assert (url.hostname, url.port) == (service, port), variable
        assert port in {p["port"] for p in services[service]["spec"]["ports"]}, variable
    assert config["POLICY_URL"].endswith("/v1")
    redis = services["redis"]["spec"]
    assert redis["type"] == "ExternalName" and redis["externalName"]
    vllm = _kind("ConfigMap")["vllm-config"]["data"]
    assert config["POLICY_MODEL"] == vllm["SERVED_MODEL_NAME"]


def test_services_select_deployment_pods_and_their_ports() -> None:
    for name, service in _kind("Service").items():
        spec = service["spec"]
        if spec.get("type") == "ExternalName":
            continue
        (deployment,) = _pods_selected(spec["selector"])
        (container,) = _containers(_kind("Deployment")[deployment])
        ports = {p["name"]: p["containerPort"] for p in container["ports"]}
        for port in spec["ports"]:
            assert port["targetPort"] in ports, f"{name}: {port['targetPort']}"
            assert port["port"] == ports[port["targetPort"]], name
    assert set(OURS) | {"vllm"} <= set(_kind("Service"))


def test_autoscalers_and_disruption_budgets_target_existing_deployments() -> None:
    deployments = _kind("Deployment")
    scaled: dict[str, int] = {}
    for name, hpa in _kind("HorizontalPodAutoscaler").items():
        target = hpa["spec"]["scaleTargetRef"]
        assert (target["apiVersion"], target["kind"]) == ("apps/v1", "Deployment"), name
        assert target["name"] in deployments, name
        assert target["name"] not in scaled, f"{target['name']} has two autoscalers"
        scaled[target["name"]] = hpa["spec"]["minReplicas"]
        (metric,) = hpa["spec"]["metrics"]
        assert metric["resource"]["name"] == "cpu", name
    assert set(scaled) == {"gateway", "search-adapter"}
    for name, scaled_object in _kind("ScaledObject").items():
        target = scaled_object["spec"]["scaleTargetRef"]
        assert (target["apiVersion"], target["kind"]) == ("apps/v1", "Deployment"), name
        assert target["name"] in deployments, name
        assert target["name"] not in scaled, f"{target['name']} has two autoscalers"
        scaled[target["name"]] = scaled_object["spec"]["minReplicaCount"]
    assert set(scaled) == set(OURS)
    for name in scaled:
        assert "replicas" not in deployments[name]["spec"], f"{name}: the autoscaler owns it"
    budgets = _kind("PodDisruptionBudget")
    for name, budget in budgets.items():
        (deployment,) = _pods_selected(budget["spec"]["selector"]["matchLabels"])
        replicas = scaled.get(deployment) or deployments[deployment]["spec"]["replicas"]
        if "minAvailable" in budget["spec"]:
            assert budget["spec"]["minAvailable"] < replicas, name
        else:
            assert 0 < budget["spec"]["maxUnavailable"] < replicas, name
    assert {
        _pods_selected(b["spec"]["selector"]["matchLabels"])[0] for b in budgets.values()
    } == set(OURS)


def test_keda_scales_the_orchestrator_on_the_run_stream() -> None:
    (scaled_object,) = _kind("ScaledObject").values()
    assert scaled_object["apiVersion"] == "keda.sh/v1alpha1"
    spec = scaled_object["spec"]
    assert spec["scaleTargetRef"]["name"] == "orchestrator"
    assert 1 <= spec["minReplicaCount"] <= spec["maxReplicaCount"]
    assert set(spec) <= {
        "scaleTargetRef",
        "minReplicaCount",
        "maxReplicaCount",
        "pollingInterval",
        "cooldownPeriod",
        "advanced",
        "triggers",
    }
    namespace = _kustomization()["namespace"]
    redis_port = _kind("Service")["redis"]["spec"]["ports"][0]["port"]
    concurrency = int(_kind("ConfigMap")["hypereyes-config"]["data"]["ORCH_CONCURRENCY"])
    modes = set()
    for trigger in spec["triggers"]:
        assert trigger["type"] == "redis-streams"
        metadata = trigger["metadata"]
        # The KEDA operator runs in its own namespace: the Service's full name.
        assert metadata["address"] == f"redis.{namespace}.svc.cluster.local:{redis_port}"
        assert metadata["stream"] == STREAM
        assert metadata["consumerGroup"] == GROUP
        (mode,) = {"pendingEntriesCount", "lagCount", "streamLength"} & set(metadata)
        assert metadata[mode].isdigit() and int(metadata[mode]) > 0, "a quoted count"
        modes.add(mode)
        if mode == "pendingEntriesCount":
            assert int(metadata[mode]) <= concurrency, "runs in progress per worker"
    assert modes & {"pendingEntriesCount", "lagCount"}
    behavior = spec["advanced"]["horizontalPodAutoscalerConfig"]["behavior"]
    assert behavior["scaleDown"]["stabilizationWindowSeconds"] >= 60


def test_service_monitors_scrape_every_service_with_metrics() -> None:
    services = _kind("Service")
    scraped: set[str] = set()
    for name, monitor in _kind("ServiceMonitor").items():
        assert monitor["apiVersion"] == "monitoring.coreos.com/v1"
        selector = monitor["spec"]["selector"]["matchLabels"]
        matched = [
            s for s, svc in services.items() if _selects(selector, svc["metadata"]["labels"])
        ]
        assert matched, f"{name} selects no Service"
        for endpoint in monitor["spec"]["endpoints"]:
            assert endpoint["path"] == "/metrics", name
            for service in matched:
                ports = {p["name"] for p in services[service]["spec"]["ports"]}
                assert endpoint["port"] in ports, f"{name}: {service} has no {endpoint['port']}"
        scraped |= set(matched)
    assert scraped == set(OURS) | {"vllm"}
    for name, ours in OURS.items():
        assert "mount_metrics(app)" in _source(ours.app_module), f"{name} has no /metrics"
    # The same job names as deploy/prometheus (rules and dashboards select by job).
    assert _kind("ServiceMonitor")["hypereyes"]["spec"]["jobLabel"] == "app.kubernetes.io/name"
    relabel = _kind("ServiceMonitor")["vllm"]["spec"]["endpoints"][0]["relabelings"]
    assert {"action": "replace", "targetLabel": "job", "replacement": "policy"} in relabel


def test_vllm_runs_the_shared_serve_script_on_a_gpu() -> None:
    deployment = _kind("Deployment")["vllm"]
    pod = deployment["spec"]["template"]["spec"]
    container = _container("vllm")
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert container["image"] == compose["services"]["vllm"]["image"]
    assert container["command"] == ["/bin/bash", "/deploy/vllm/serve.sh"]
    gpus = container["resources"]["limits"]["nvidia.com/gpu"]
    assert gpus == 1 == container["resources"]["requests"]["nvidia.com/gpu"]
    config = _kind("ConfigMap")["vllm-config"]["data"]
    assert int(config["TENSOR_PARALLEL_SIZE"]) == gpus
    assert config["HYPEREYES_MODEL"]
    mounts = {m["mountPath"]: m for m in container["volumeMounts"]}
    volumes = {v["name"]: v for v in pod["volumes"]}
    script = volumes[mounts["/deploy/vllm"]["name"]]["configMap"]
    (generator,) = [
        g for g in _kustomization()["configMapGenerator"] if g["name"] == script["name"]
    ]
    assert generator["files"] == ["serve.sh=../vllm/serve.sh"]
    assert (ROOT / "deploy/vllm/serve.sh").is_file()
    assert mounts["/deploy/vllm"]["readOnly"] is True
    claim = volumes[mounts["/models"]["name"]]["persistentVolumeClaim"]["claimName"]
    assert claim in _kind("PersistentVolumeClaim")
    assert config["HYPEREYES_MODEL"].startswith("/models/")
    assert config["HF_HOME"].startswith("/models/")
    assert volumes[mounts["/dev/shm"]["name"]]["emptyDir"]["medium"] == "Memory"
    assert deployment["spec"]["strategy"] == {"type": "Recreate"}


# --- who may talk to whom ------------------------------------------------------------

NAMESPACE = "hypereyes"
INGRESS_NS = {"kubernetes.io/metadata.name": "ingress-nginx"}
MONITORING_NS = {"kubernetes.io/metadata.name": "monitoring"}
OUR_NS = {"kubernetes.io/metadata.name": NAMESPACE}


@dataclass(frozen=True)
class Peer:
    """One end of a connection: a pod's labels and its namespace's, or an address."""

    labels: dict[str, str] | None = None
    namespace: dict[str, str] | None = None
    address: str | None = None

    @classmethod
    def pod(cls, name: str) -> "Peer":
        labels = _kind("Deployment")[name]["spec"]["template"]["metadata"]["labels"]
        return cls(labels, OUR_NS)


def _policies_of(pod: Peer, direction: str) -> list[Resource]:
    return [
        policy
        for policy in _kind("NetworkPolicy").values()
        if direction in policy["spec"]["policyTypes"]
        and _selects(policy["spec"]["podSelector"].get("matchLabels", {}), pod.labels or {})
    ]


def _peer_matches(rule_peer: Resource, peer: Peer) -> bool:
    if "ipBlock" in rule_peer:
        if peer.address is None:
            return False
        block = rule_peer["ipBlock"]
        address = ipaddress.ip_address(peer.address)
        inside = address in ipaddress.ip_network(block["cidr"])
        return inside and not any(
            address in ipaddress.ip_network(e) for e in block.get("except", [])
        )
    if peer.labels is None:
        return False
    namespace = rule_peer.get("namespaceSelector")
    if namespace is None and peer.namespace != OUR_NS:
        return False  # a bare podSelector selects pods of the policy's own namespace
    if namespace is not None and not _selects(
        namespace.get("matchLabels", {}), peer.namespace or {}
    ):
        return False
    pods = rule_peer.get("podSelector")
    return pods is None or _selects(pods.get("matchLabels", {}), peer.labels)


def _rule_allows(rule: Resource, key: str, peer: Peer, port: int) -> bool:
    ports = rule.get("ports")
    if ports is not None and not any(p["port"] == port and p["protocol"] == "TCP" for p in ports):
        return False
    peers = rule.get(key)
    return peers is None or any(_peer_matches(p, peer) for p in peers)


def _allowed(source: Peer, target: Peer, port: int) -> bool:
    """Whether the policies let `source` open a TCP connection to `target`:`port` (each
    end's own policies, where it is one of our pods)."""
    if source.namespace == OUR_NS:
        rules = [r for p in _policies_of(source, "Egress") for r in p["spec"].get("egress", [])]
        if not any(_rule_allows(r, "to", target, port) for r in rules):
            return False
    if target.namespace == OUR_NS:
        rules = [r for p in _policies_of(target, "Ingress") for r in p["spec"].get("ingress", [])]
        if not any(_rule_allows(r, "from", source, port) for r in rules):
            return False
    return True


def test_network_policies_deny_by_default_and_allow_exactly_the_design() -> None:
    policies = _kind("NetworkPolicy")
    deny = policies["default-deny"]["spec"]
    assert deny == {"podSelector": {}, "policyTypes": ["Ingress", "Egress"]}
    gateway, worker, adapter, vllm = (
        Peer.pod(n) for n in ("gateway", "orchestrator", "search-adapter", "vllm")
    )
    ingress = Peer({"app.kubernetes.io/name": "ingress-nginx"}, INGRESS_NS)
    prometheus = Peer({"app.kubernetes.io/name": "prometheus"}, MONITORING_NS)
    stranger = Peer({"app": "anything"}, {"kubernetes.io/metadata.name": "default"})
    redis, serpapi, internal = (
        Peer(address="203.0.113.7"),
        Peer(address="34.1.2.3"),
        Peer(address="10.1.2.3"),
    )
    allowed = [
        (ingress, gateway, 8080),
        (ingress, adapter, 8089),  # the public listener: signed images
        (worker, vllm, 8000),
        (worker, adapter, 8090),
        (gateway, redis, 6379),
        (worker, redis, 6379),
        (adapter, redis, 6379),
        (adapter, serpapi, 443),
        (vllm, serpapi, 443),  # the Hugging Face hub
        *(
            (prometheus, pod, port)
            for pod, port in ((gateway, 8080), (worker, 8091), (adapter, 8090), (vllm, 8000))
        ),
    ]
    denied = [
        (ingress, adapter, 8090),  # the search API never faces the outside
        (ingress, vllm, 8000),
        (ingress, worker, 8091),
        (gateway, adapter, 8090),
        (gateway, vllm, 8000),
        (adapter, vllm, 8000),
        (vllm, adapter, 8090),
        (stranger, adapter, 8090),
        (stranger, adapter, 8089),
        (stranger, vllm, 8000),
        (stranger, gateway, 8080),
        (adapter, internal, 443),  # no reaching inside over the SerpAPI rule
        (gateway, serpapi, 443),
        (worker, serpapi, 443),
    ]
    for source, target, port in allowed:
        assert _allowed(source, target, port), (source, target, port)
    for source, target, port in denied:
        assert not _allowed(source, target, port), (source, target, port)
    for name in _kind("Deployment"):  # every pod has policies of its own both ways
        pod = Peer.pod(name)
        assert len(_policies_of(pod, "Ingress")) >= 2 and len(_policies_of(pod, "Egress")) >= 3


def test_the_ingress_exposes_the_gateway_and_the_signed_images_only() -> None:
    (ingress,) = _kind("Ingress").values()
    services = _kind("Service")
    (rule,) = ingress["spec"]["rules"]
    routes = {
        path["path"]: (
            path["backend"]["service"]["name"],
            path["backend"]["service"]["port"]["name"],
        )
        for path in rule["http"]["paths"]
    }
    assert routes == {"/v1/images/": ("search-adapter-public", "public"), "/": ("gateway", "http")}
    public = services["search-adapter-public"]["spec"]
    assert [p["name"] for p in public["ports"]] == ["public"]
    assert "hypereyes.io/metrics" not in services["search-adapter-public"]["metadata"]["labels"]
    assert [p["name"] for p in services["search-adapter"]["spec"]["ports"]] == ["http"]
    assert serves("hypereyes_search.public", "/v1/images/{token}")
    config = _kind("ConfigMap")["hypereyes-config"]["data"]
    assert config["PUBLIC_BASE_URL"] == f"https://{rule['host']}"
    assert ingress["spec"]["tls"][0]["hosts"] == [rule["host"]]


def test_internal_apis_get_the_service_token_and_keda_the_redis_user() -> None:
    for name in ("orchestrator", "search-adapter"):
        refs = [s["secretRef"]["name"] for s in _container(name)["envFrom"] if "secretRef" in s]
        assert "hypereyes-service" in refs and "hypereyes-redis" in refs, name
    for name in ("gateway", "orchestrator", "search-adapter"):
        redis = [s["secretRef"] for s in _container(name)["envFrom"] if "secretRef" in s]
        assert {"name": "hypereyes-redis"} in redis, f"{name}: the Redis Secret is required"
    (token,) = [e for e in _container("vllm")["env"] if e["name"] == "HYPEREYES_SERVICE_TOKEN"]
    assert token["valueFrom"]["secretKeyRef"] == {
        "name": "hypereyes-service",
        "key": "HYPEREYES_SERVICE_TOKEN",
    }
    (auth,) = _kind("TriggerAuthentication").values()
    targets = {t["parameter"]: (t["name"], t["key"]) for t in auth["spec"]["secretTargetRef"]}
    assert targets == {
        "username": ("hypereyes-redis", "REDIS_USERNAME"),
        "password": ("hypereyes-redis", "REDIS_PASSWORD"),
    }
    examples = _kind("Secret", _files()[SECRET_EXAMPLE])
    assert {"REDIS_URL", "REDIS_USERNAME", "REDIS_PASSWORD"} <= set(
        examples["hypereyes-redis"]["stringData"]
    )
    (scaled_object,) = _kind("ScaledObject").values()
    for trigger in scaled_object["spec"]["triggers"]:
        assert trigger["authenticationRef"] == {"name": auth["metadata"]["name"]}
