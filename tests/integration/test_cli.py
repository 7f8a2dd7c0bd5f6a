"""`hypereyes up`, the command behind `make up`, as a user runs it."""

import contextlib
import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from hypereyes_cli.up import _examples
from hypereyes_harness.supervisor import free_port, port_is_free, wait_until

pytestmark = pytest.mark.procs  # the CLI as a process, and the stacks it starts

HYPEREYES = [sys.executable, "-m", "hypereyes_cli"]
ROOT = Path(__file__).resolve().parents[2]


def other_ports(*names: str) -> list[str]:
    return [flag for name in names for flag in (f"--{name}-port", str(free_port()))]


def run(argv: list[str], **kwargs: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run(  # noqa: PLW1510 (callers assert the exit status)
        argv, capture_output=True, text=True, timeout=60, cwd=ROOT, **kwargs
    )


def _two_free_ports() -> int:
    """A free port whose next one is free too."""
    while not port_is_free("127.0.0.1", (port := free_port()) + 1):
        pass
    return port


@contextlib.contextmanager
def up(flags: list[str], env: dict[str, str], cwd: Path, folder: Path) -> Iterator[str]:
    """`hypereyes up` running, once it says it is ready: what it printed. Ctrl-C at the end,
    and it exits 0."""
    out = (folder / "out.txt").open("w+")
    proc = subprocess.Popen(
        [*HYPEREYES, "up", *flags], env=env, stdout=out, stderr=subprocess.STDOUT, cwd=cwd
    )
    try:
        wait_until(
            lambda: "Ctrl-C stops everything" in Path(out.name).read_text(),
            timeout_s=90,
            what="hypereyes up to be ready",
        )
        yield Path(out.name).read_text()
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0


def test_up_runs_the_stack_and_its_printed_examples_work(redis_url: str, tmp_path: Path) -> None:
    ports = {name: free_port() for name in ("search", "search-public", "policy", "gateway")}
    ports["worker"] = _two_free_ports()
    flags = [f for name, port in ports.items() for f in (f"--{name}-port", str(port))]
    flags += ["--workers", "2", "--gateway-workers", "2"]
    env = {k: v for k, v in os.environ.items() if k != "HYPEREYES_API_KEYS"}
    gateway = f"http://127.0.0.1:{ports['gateway']}"
    with up(flags, {**env, "REDIS_URL": redis_url}, ROOT, tmp_path) as printed:
        assert f"using the Redis at REDIS_URL: {redis_url}" in printed  # the one it was given
        names = ("search adapter", "policy simulator", "orchestrator worker 1")
        for name in names:
            assert f"{name}: http://127.0.0.1:" in printed
        second = f"orchestrator worker 2: http://127.0.0.1:{ports['worker'] + 1}"
        assert second in printed
        assert f"gateway (2 processes): {gateway} (log: " in printed
        assert f"run viewer: {gateway}/ (enter the development API key there once)" in printed
        assert "run viewer" in httpx.get(f"{gateway}/").text
        assert httpx.get(f"http://127.0.0.1:{ports['worker'] + 1}/readyz").status_code == 200
        key = printed.split("development API key: ", 1)[1].split()[0]
        assert (ROOT / ".hypereyes/dev_api_key").read_text().strip() == key
        # The printed curl, as httpx sends it (no curl binary needed).
        assert f"curl -s {gateway}/v1/ask -H 'Authorization: Bearer {key}'" in printed
        with (ROOT / "demo/two_people.jpg").open("rb") as image:
            answer = httpx.post(
                f"{gateway}/v1/ask",
                headers={"Authorization": f"Bearer {key}"},
                files={"image": image},
                data={"question": "Who are the two people in this picture?"},
                timeout=60,
            ).json()
        assert answer["status"] == "completed" and answer["tool_rounds"] == 2
        _printed_examples_work(printed, gateway, env)
    for freed in [*ports.values(), ports["worker"] + 1]:  # the children are gone with it
        assert port_is_free("127.0.0.1", freed)


def _printed_examples_work(printed: str, gateway: str, env: dict[str, str]) -> None:
    """`up`'s printed `hypereyes ask` lines (an image, then text only, then a follow-up in
    that session) and its openai program, run as printed: the gateway's moved port is in
    them."""
    image_line, text_line = [line for line in printed.splitlines() if "hypereyes ask " in line]
    argv = shlex.split(image_line.replace(".venv/bin/hypereyes", ""))
    assert argv[:3] == ["ask", "--url", gateway]
    asked = run([*HYPEREYES, *argv], env=env)
    assert asked.returncode == 0, asked.stderr
    assert "[turn 1]" in asked.stdout and "completed · " in asked.stdout
    # Each region with its new id and box, from the typed events (no text re-parsed).
    assert re.search(r"→ image_search img_0: img_1 \[[\d., ]+\], img_2 \[", asked.stdout)
    assert re.search(r"^    img_1: \d+ results$", asked.stdout, flags=re.M)
    as_json = run([*HYPEREYES, *argv, "--json"], env=env)
    assert as_json.returncode == 0, as_json.stderr
    assert json.loads(as_json.stdout)["tool_rounds"] == 2  # JSON only, for scripts
    # A question with no image, then a follow-up in its session.
    text_only = run(
        [*HYPEREYES, *shlex.split(text_line.replace(".venv/bin/hypereyes", ""))], env=env
    )
    assert text_only.returncode == 0, text_only.stderr
    assert "completed · " in text_only.stdout
    session = text_only.stdout.rstrip().rsplit("session ", 1)[1]
    follow_up = ["ask", "--url", gateway, "--session", session, "And when was she born?"]
    followed = run([*HYPEREYES, *follow_up], env=env)
    assert followed.returncode == 0, followed.stderr
    assert "completed · " in followed.stdout
    assert followed.stdout.rstrip().endswith(f"session {session}")
    snippet = printed.split("<<'PY'\n", 1)[1].split("\nPY", 1)[0]
    replied = run([sys.executable, "-"], input=snippet, env=env)
    assert replied.returncode == 0, replied.stderr
    assert replied.stdout.strip()


@pytest.mark.parametrize(
    ("flag", "service"),
    [
        ("--search-port", "search adapter"),
        ("--search-public-port", "search adapter's public listener"),
    ],
)
def test_up_reports_a_taken_port_naming_its_service_and_flag_and_starts_nothing(
    redis_url: str, flag: str, service: str
) -> None:
    flags = {name: str(free_port()) for name in ("--search-port", "--search-public-port")}
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        flags[flag] = str(port)
        result = subprocess.run(
            [
                *HYPEREYES,
                "up",
                *(f for pair in flags.items() for f in pair),
                *other_ports("policy", "worker", "gateway"),
            ],
            env={**os.environ, "REDIS_URL": redis_url},
            capture_output=True,
            check=False,
            text=True,
            timeout=60,
        )
    assert result.returncode != 0
    assert f"port {port} on 127.0.0.1 ({service}) is taken" in result.stderr
    assert f'move it with {flag} (make up UP_ARGS="{flag} PORT")' in result.stderr
    assert "Traceback" not in result.stderr
    assert "using the Redis" not in result.stdout  # checked before anything else


def test_up_without_redis_url_runs_a_private_redis_of_its_own(tmp_path: Path) -> None:
    """Never a Redis it was not given: its own, durable in `.hypereyes/redis` (here under
    the folder it runs in)."""
    flags = other_ports("search", "search-public", "policy", "worker", "gateway")
    env = {k: v for k, v in os.environ.items() if k not in ("REDIS_URL", "HYPEREYES_API_KEYS")}
    with up(flags, env, tmp_path, tmp_path) as printed:
        assert "started a private redis-server at redis://127.0.0.1:" in printed
        assert "(append-only, in .hypereyes/redis)" in printed
        assert "using the Redis" not in printed
    assert list((tmp_path / ".hypereyes" / "redis").iterdir())  # its append-only files


def test_up_reports_an_unreachable_redis() -> None:
    result = subprocess.run(
        [*HYPEREYES, "up", *other_ports("search", "policy", "worker", "gateway")],
        env={**os.environ, "REDIS_URL": f"redis://127.0.0.1:{free_port()}/0"},
        capture_output=True,
        check=False,
        text=True,
        timeout=60,
    )
    assert result.returncode != 0
    assert "is not reachable" in result.stderr


@pytest.mark.parametrize("key", [None, "hx-dev-printed-key"])
def test_up_examples_send_the_key_once_a_shell_has_read_them(
    key: str | None, tmp_path: Path
) -> None:
    """The examples as bash reads them, with HYPEREYES_API_KEY set: `curl` and `openai`
    stand-ins say what key they were given (no key is ever a literal `$HYPEREYES_API_KEY`)."""
    printed = _examples("http://127.0.0.1:1", key)
    expected = key or "hx-key-from-the-environment"
    env = {**os.environ, "HYPEREYES_API_KEY": "hx-key-from-the-environment"}
    lines = printed.splitlines()
    start = next(n for n, line in enumerate(lines) if line.strip().startswith("curl "))
    curl = "\n".join(lines[start : start + 2])  # the command and its continuation line
    stand_in = 'curl() { printf "%s\\n" "$@"; }\n'
    said = subprocess.run(
        ["bash", "-c", stand_in + curl], capture_output=True, text=True, env=env, check=True
    )
    assert f"Authorization: Bearer {expected}" in said.stdout.splitlines(), said.stdout
    (tmp_path / "openai.py").write_text(
        "class OpenAI:\n"
        "    def __init__(self, base_url, api_key):\n"
        "        print(f'api_key={api_key}')\n"
        "        raise SystemExit(0)\n"
    )
    heredoc = printed[printed.index(".venv/bin/python - <<'PY'") :]
    heredoc = heredoc.replace(".venv/bin/python", shlex.quote(sys.executable), 1)
    ran = subprocess.run(
        ["bash", "-c", heredoc],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**env, "PYTHONPATH": str(tmp_path)},
        check=False,
    )
    assert ran.returncode == 0, ran.stderr
    assert ran.stdout.splitlines() == [f"api_key={expected}"]
