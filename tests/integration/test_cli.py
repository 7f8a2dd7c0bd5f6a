"""`hypereyes up`, the command behind `make up`, as a user runs it."""

import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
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


def test_up_runs_the_stack_and_its_printed_examples_work(redis_url: str, tmp_path: Path) -> None:
    ports = {name: free_port() for name in ("search", "policy", "gateway")}
    ports["worker"] = _two_free_ports()
    out = (tmp_path / "out.txt").open("w+")
    flags = [f for name, port in ports.items() for f in (f"--{name}-port", str(port))]
    flags += ["--workers", "2", "--gateway-workers", "2"]
    env = {k: v for k, v in os.environ.items() if k != "HYPEREYES_API_KEYS"}
    proc = subprocess.Popen(
        [*HYPEREYES, "up", *flags],
        env={**env, "REDIS_URL": redis_url},
        stdout=out,
        stderr=subprocess.STDOUT,
        cwd=ROOT,
    )
    gateway = f"http://127.0.0.1:{ports['gateway']}"
    try:
        wait_until(
            lambda: "Ctrl-C stops everything" in Path(out.name).read_text(),
            timeout_s=90,
            what="hypereyes up to be ready",
        )
        printed = Path(out.name).read_text()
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
        # The printed `hypereyes ask` and openai examples, run as printed.
        ask_line = next(line for line in printed.splitlines() if "hypereyes ask " in line)
        argv = shlex.split(ask_line.replace(".venv/bin/hypereyes", ""))
        asked = run([*HYPEREYES, *argv, "--url", gateway], env=env)
        assert asked.returncode == 0, asked.stderr
        assert "[turn 1]" in asked.stdout and "completed · " in asked.stdout
        # Each region with its new id and box, from the typed events (no text re-parsed).
        assert re.search(r"→ image_search img_0: img_1 \[[\d., ]+\], img_2 \[", asked.stdout)
        assert re.search(r"^    img_1: \d+ results$", asked.stdout, flags=re.M)
        as_json = run([*HYPEREYES, *argv, "--url", gateway, "--json"], env=env)
        assert as_json.returncode == 0, as_json.stderr
        assert json.loads(as_json.stdout)["tool_rounds"] == 2  # JSON only, for scripts
        snippet = printed.split("<<'PY'\n", 1)[1].split("\nPY", 1)[0]
        replied = run([sys.executable, "-"], input=snippet, env=env)
        assert replied.returncode == 0, replied.stderr
        assert replied.stdout.strip()
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    for freed in [*ports.values(), ports["worker"] + 1]:  # the children are gone with it
        assert port_is_free("127.0.0.1", freed)


def test_up_reports_a_taken_port(redis_url: str) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = subprocess.run(
            [
                *HYPEREYES,
                "up",
                "--search-port",
                str(port),
                *other_ports("policy", "worker", "gateway"),
            ],
            env={**os.environ, "REDIS_URL": redis_url},
            capture_output=True,
            check=False,
            text=True,
            timeout=60,
        )
    assert result.returncode != 0
    assert f"port {port} on 127.0.0.1 is taken" in result.stderr
    assert "Traceback" not in result.stderr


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
