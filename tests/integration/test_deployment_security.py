"""Deployment security with real processes: the search adapter's public listener serves a
signed image and nothing else; internal APIs need the service token (several during a
rotation); a service started without one refuses to; the whole stack runs on a Redis
that demands an ACL user limited to our keys and commands, over TLS too; a service whose
Redis credentials are refused stops at start saying so; no token or password leaks."""

import base64
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import redis

from demo.mosaics import HERE, MOSAICS
from hypereyes.images import content_hash
from hypereyes_harness.procs import PUBLIC_URLS, ROOT, SERVICE_AUTH, SERVICE_TOKEN, start_policy_sim
from hypereyes_harness.stack import stack
from hypereyes_harness.supervisor import Process, free_port, wait_until
from hypereyes_search.signing import ImageURLSigner
from tests.cluster import ClusterServers
from tests.conftest import AdapterFactory

SIGNING_KEY = "security-test-signing-key"
PASSWORD = "hx-acl-password-for-tests"
START_SCRIPT = ROOT / "deploy/redis/start.sh"


def _acl(password: str) -> str:
    """The ACL user compose's Redis runs with (deploy/redis/start.sh), for `password`."""
    (rule,) = [line for line in START_SCRIPT.read_text().splitlines() if line.startswith("user hy")]
    return rule.replace("${REDIS_PASSWORD}", password)


def _png() -> bytes:
    return (HERE / MOSAICS[0].file).read_bytes()


def test_the_public_listener_serves_a_signed_image_and_404_to_everything_else(
    start_adapter: AdapterFactory, redis_sync: redis.Redis
) -> None:
    _, url = start_adapter(SEARCH_URL_SIGNING_KEY=SIGNING_KEY)
    public = PUBLIC_URLS[url]
    image = _png()
    sha = content_hash(image)
    redis_sync.set(f"hx:img:{sha}", image, ex=60)
    signer = ImageURLSigner(SIGNING_KEY.encode(), ttl_s=60)
    link = f"{public}/v1/images/{signer.sign(sha)}"

    fetched = httpx.get(link)
    assert fetched.status_code == 200 and fetched.content == image
    assert httpx.head(link).status_code == 200
    refused = {
        "tampered": f"{link[:-3]}AAA",
        "expired": f"{public}/v1/images/{signer.sign(sha, now=time.time() - 120)}",
        "forged": f"{public}/v1/images/{sha}.9999999999.forged",
        "unsigned": f"{public}/v1/images/{sha}",
    }
    for case, address in refused.items():
        response = httpx.get(address)
        assert response.status_code == 404, case
        assert response.json()["error"]["message"].startswith("no such image"), case
    # Nothing else is there, even for a caller holding the service token.
    for method, path in [
        ("POST", "/v1/search"),
        ("GET", "/v1/search"),
        ("GET", "/"),
        ("GET", "/docs"),
        ("GET", "/openapi.json"),
        ("GET", "/metrics"),
        ("GET", "/healthz"),
        ("GET", "/readyz"),
        ("POST", link.removeprefix(public)),
        ("DELETE", link.removeprefix(public)),
        # A trailing slash is not redirected (to a URL built from the request's Host).
        ("GET", link.removeprefix(public) + "/"),
        ("GET", "/v1/images/x/"),
    ]:
        response = httpx.request(
            method, f"{public}{path}", json={"entries": [{"text": "x"}]}, headers=SERVICE_AUTH
        )
        assert response.status_code == 404, (method, path, response.text)
        assert "signed image links only" in response.json()["error"]["message"]

    metrics = httpx.get(f"{url}/metrics").text
    for outcome, count in (("served", 2), ("invalid", 4), ("not_found", 12)):
        sample = f'hypereyes_search_public_requests_total{{outcome="{outcome}"}} {count:.1f}'
        assert sample in metrics, outcome


@pytest.mark.procs
def test_no_service_redirects_a_trailing_slash_nor_names_the_requests_host() -> None:
    """FastAPI's redirect_slashes would answer `/v1/runs/` with a redirect to
    `http://<Host>/v1/runs`: a Host a client chose, reflected. Every app says 404."""
    with stack() as running:
        urls = {service.name: service.url for service in running.spec.services()}
        adapter, auth = urls["search-adapter"], running.headers()
        checks = [
            (running.gateway, "/v1/runs/", auth),
            (running.gateway, "/v1/models/", auth),
            (running.gateway, "/healthz/", {}),
            (urls["orchestrator"], "/readyz/", {}),
            (adapter, "/v1/search/", SERVICE_AUTH),
            (adapter, "/healthz/", SERVICE_AUTH),
            (f"http://127.0.0.1:{running.spec.ports.search_public[0]}", "/v1/images/x/", {}),
            (urls["policy-sim"], "/v1/models/", SERVICE_AUTH),
        ]
        for base, path, headers in checks:
            response = httpx.get(f"{base}{path}", headers={**headers, "Host": "evil.example"})
            where = (base, path, response.status_code, response.headers)
            assert response.status_code == 404, where
            assert "evil.example" not in f"{response.headers} {response.text}", where


def test_search_needs_the_service_token_and_accepts_each_of_a_rotation(
    start_adapter: AdapterFactory, redis_sync: redis.Redis
) -> None:
    new = "hx-rotated-service-token-new"
    _, url = start_adapter(HYPEREYES_SERVICE_TOKEN=f"{new},{SERVICE_TOKEN}")
    body = {"entries": [{"text": "Hubble"}]}
    for headers, reason in (
        ({}, "carries no service token"),
        ({"Authorization": "Bearer hx-a-token-that-is-wrong"}, "not valid"),
        ({"Authorization": f"Basic {base64.b64encode(b'a:b').decode()}"}, "not valid"),
    ):
        response = httpx.post(f"{url}/v1/search", json=body, headers=headers)
        assert response.status_code == 401 and response.headers["www-authenticate"] == "Bearer"
        assert reason in response.json()["error"]["message"]
        assert "HYPEREYES_SERVICE_TOKEN" in response.json()["error"]["message"]
    assert list(redis_sync.scan_iter("hx:search:*")) == []  # nothing was searched

    for token in (new, SERVICE_TOKEN):  # the new one and the one being retired
        auth = {"Authorization": f"Bearer {token}"}
        assert httpx.post(f"{url}/v1/search", json=body, headers=auth).status_code == 200
    assert list(redis_sync.scan_iter("hx:search:*")) != []  # searched, and cached, now
    for open_path in ("/healthz", "/readyz", "/metrics"):
        assert httpx.get(f"{url}{open_path}").status_code == 200
    metrics = httpx.get(f"{url}/metrics").text
    assert 'hypereyes_service_auth_refused_total{reason="missing"} 1.0' in metrics
    assert 'hypereyes_service_auth_refused_total{reason="wrong"} 2.0' in metrics
    assert new not in metrics and SERVICE_TOKEN not in metrics


@pytest.mark.procs
def test_policy_sim_needs_the_service_token_as_vllm_needs_its_api_key() -> None:
    proc, url = start_policy_sim({})
    try:
        body = {"model": "hypereyes-policy-sim", "messages": [{"role": "user", "content": "hi"}]}
        assert httpx.post(f"{url}/v1/chat/completions", json=body).status_code == 401
        assert httpx.get(f"{url}/v1/models").status_code == 401
        assert httpx.get(f"{url}/v1/models", headers=SERVICE_AUTH).status_code == 200
        assert httpx.get(f"{url}/health").status_code == 200
    finally:
        proc.stop()


@pytest.mark.parametrize("module", ["hypereyes_search", "hypereyes_policy_sim"])
@pytest.mark.procs
def test_a_service_with_an_internal_api_refuses_to_start_without_a_token(module: str) -> None:
    env = {"HYPEREYES_SERVICE_TOKEN": "", "REDIS_URL": "redis://127.0.0.1:1/0"}
    done = _run_briefly(module, env)
    assert done.returncode != 0
    assert "HYPEREYES_SERVICE_TOKEN is not set" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.procs
def test_a_short_token_is_refused_without_being_echoed() -> None:
    done = _run_briefly("hypereyes_search", {"HYPEREYES_SERVICE_TOKEN": "short-secret"})
    assert done.returncode != 0 and "service token 1 is not usable" in done.stderr
    assert "short-secret" not in done.stderr


def _run_briefly(module: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    argv = [sys.executable, "-m", module, "--port", str(free_port())]
    environment = {**os.environ, **env}
    return subprocess.run(
        argv, env=environment, cwd=ROOT, capture_output=True, text=True, timeout=60, check=False
    )


class AclRedis:
    """redis-server demanding the `hypereyes` ACL user (the default user off), optionally
    over TLS only; or, `requirepass`, the default user with a password (Redis's older
    way). Its configuration is a file (no password in its command line)."""

    def __init__(self, folder: Path, *, tls: bool = False, requirepass: bool = False) -> None:
        self.port = free_port()
        self.folder = folder
        self.tls = tls
        self.user = "default" if requirepass else "hypereyes"
        folder.mkdir(parents=True, exist_ok=True)
        users = [f"requirepass {PASSWORD}"] if requirepass else [_acl(PASSWORD), "user default off"]
        lines = [*users, f"dir {folder}", "save ''", "bind 127.0.0.1"]
        if tls:
            self.ca = _certificates(folder)
            lines += [
                "port 0",
                f"tls-port {self.port}",
                f"tls-cert-file {folder / 'server.crt'}",
                f"tls-key-file {folder / 'server.key'}",
                f"tls-ca-cert-file {self.ca}",
                "tls-auth-clients no",
            ]
        else:
            lines.append(f"port {self.port}")
        (folder / "redis.conf").write_text("\n".join(lines) + "\n")
        folder.joinpath("redis.conf").chmod(0o600)

    def url(self, password: str = PASSWORD) -> str:
        scheme = "rediss" if self.tls else "redis"
        query = f"?ssl_ca_certs={self.ca}" if self.tls else ""
        user = "" if self.user == "default" else self.user
        return f"{scheme}://{user}:{password}@127.0.0.1:{self.port}/0{query}"

    def start(self) -> Process:
        proc = Process("redis", ["redis-server", str(self.folder / "redis.conf")])

        def up() -> bool:
            try:
                return bool(redis.Redis.from_url(self.url(), socket_timeout=1).ping())
            except redis.RedisError:
                return False

        wait_until(up, timeout_s=15, what="redis-server with an ACL user")
        return proc


def _certificates(folder: Path) -> Path:
    """A CA and a server certificate for 127.0.0.1, made with openssl."""

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True)

    key = ("-newkey", "rsa:2048", "-nodes")
    openssl("req", "-x509", *key, "-days", "1", "-subj", "/CN=hx-ca", "-keyout", "ca.key",
            "-out", "ca.crt")  # fmt: skip
    openssl("req", *key, "-subj", "/CN=127.0.0.1", "-keyout", "server.key", "-out",
            "server.csr")  # fmt: skip
    (folder / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    openssl("x509", "-req", "-in", "server.csr", "-CA", "ca.crt", "-CAkey", "ca.key",
            "-CAcreateserial", "-days", "1", "-extfile", "san.ext",
            "-out", "server.crt")  # fmt: skip
    return folder / "ca.crt"


@pytest.fixture(params=["acl", "acl-tls", "requirepass"])
def acl_redis(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[AclRedis]:
    kind = request.param
    server = AclRedis(tmp_path / "redis", tls=kind == "acl-tls", requirepass=kind == "requirepass")
    proc = server.start()
    try:
        yield server
    finally:
        proc.stop()


def test_the_stack_runs_on_a_redis_with_an_acl_user_and_leaks_no_secret(
    acl_redis: AclRedis,
) -> None:
    image = base64.b64encode(_png()).decode()
    body = {"question": MOSAICS[0].question, "images": [{"data": f"data:image/png;base64,{image}"}]}
    with stack(redis=acl_redis.url()) as running:
        answer = httpx.post(
            f"{running.gateway}/v1/ask", json=body, headers=running.headers(), timeout=120
        )
        assert answer.status_code == 200, answer.text
        assert answer.json()["status"] == "completed" and answer.json()["tool_invocations"] > 0
        run_id = answer.json()["id"]
        events = httpx.get(f"{running.gateway}/v1/runs/{run_id}/events", headers=running.headers())
        assert "run.finished" in events.text
        metrics = httpx.get(f"{running.gateway}/metrics").text
        logs = [proc.log() for proc in running.procs]
    stored = redis.Redis.from_url(acl_redis.url())
    values = b"".join(stored.dump(key) or b"" for key in stored.scan_iter("*"))
    assert values  # the run, its events, the search cache
    for secret in (PASSWORD, SERVICE_TOKEN):
        assert secret.encode() not in values
        for text in (metrics, *logs):
            assert secret not in text


def test_refused_redis_credentials_stop_a_service_at_start(acl_redis: AclRedis) -> None:
    wrong = acl_redis.url(password="not-the-password")
    for module in ("hypereyes_gateway", "hypereyes_orchestrator", "hypereyes_search"):
        env = {"REDIS_URL": wrong, "HYPEREYES_API_KEYS": "0" * 64}
        done = _run_briefly(module, env)
        assert done.returncode != 0, module
        assert f"Redis refused REDIS_URL's credentials (user {acl_redis.user!r})" in done.stderr, (
            module,
            done.stderr,
        )
        assert "not-the-password" not in done.stderr and "Traceback" not in done.stderr


@pytest.mark.procs
def test_the_stack_runs_on_a_redis_cluster_with_the_acl_user(tmp_path: Path) -> None:
    """The same ACL user on every node of a cluster: the cluster client finds the nodes
    (`CLUSTER SLOTS`/`SHARDS`, in the rule) and signs in to each, pub/sub's node too."""
    admin = "hx-cluster-admin-password"
    rule = _acl(PASSWORD).split()[1:]  # `user NAME …` as redis-server's --user flag
    flags = ["--user", *rule, "--requirepass", admin]
    cluster = ClusterServers(tmp_path / "cluster", node_args=flags, admin_password=admin)
    cluster.start()
    try:
        url = f"redis://hypereyes:{PASSWORD}@127.0.0.1:{cluster.ports[1]}/0"
        image = base64.b64encode(_png()).decode()
        body = {
            "question": MOSAICS[0].question,
            "images": [{"data": f"data:image/png;base64,{image}"}],
        }
        with stack(redis=url, common_env={"REDIS_CLUSTER": "true"}) as running:
            answer = httpx.post(
                f"{running.gateway}/v1/ask", json=body, headers=running.headers(), timeout=120
            )
        assert answer.status_code == 200, answer.text
        assert answer.json()["status"] == "completed" and answer.json()["tool_invocations"] > 0
        anonymous = redis.Redis(host="127.0.0.1", port=cluster.ports[0])
        with pytest.raises(redis.AuthenticationError):
            anonymous.ping()
    finally:
        cluster.stop()
