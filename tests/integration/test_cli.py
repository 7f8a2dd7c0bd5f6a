"""`hypereyes up`, the command behind `make up`, as a user runs it."""

import json
import os
import shlex
import signal
import socket
import subprocess
import sys
from pathlib import Path

import httpx

from hypereyes.supervisor import free_port, port_is_free, wait_until

HYPEREYES = [sys.executable, "-m", "hypereyes.cli"]
ROOT = Path(__file__).resolve().parents[2]


def test_up_serves_search_and_runs_and_stops_cleanly_on_ctrl_c(
    redis_url: str, tmp_path: Path
) -> None:
    port, policy_port, worker_port = free_port(), free_port(), free_port()
    out = (tmp_path / "out.txt").open("w+")
    ports = ["--search-port", str(port), "--policy-port", str(policy_port)]
    proc = subprocess.Popen(
        [*HYPEREYES, "up", *ports, "--worker-port", str(worker_port)],
        env={**os.environ, "REDIS_URL": redis_url},
        stdout=out,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_until(
            lambda: "Ctrl-C stops everything" in Path(out.name).read_text(),
            timeout_s=60,
            what="hypereyes up to be ready",
        )
        printed = Path(out.name).read_text()
        assert f"search adapter: {url}" in printed
        assert f"policy simulator: http://127.0.0.1:{policy_port}" in printed
        models = httpx.get(f"http://127.0.0.1:{policy_port}/v1/models").json()
        assert models["data"][0]["id"] == "hypereyes-policy-sim"
        assert f"curl -s {url}/v1/search" in printed
        body = {"entries": [{"text": "first woman to command a Space Shuttle"}], "top_k": 3}
        items = httpx.post(f"{url}/v1/search", json=body).json()["results"][0]["items"]
        assert items[0]["url"] == "https://en.wikipedia.org/wiki/Eileen_Collins"
        assert f"orchestrator worker: http://127.0.0.1:{worker_port}" in printed
        # The printed run example, as a user pastes it: through Redis to the worker.
        example = printed.split("a run, through the worker:\n", 1)[1].split("\nCtrl-C")[0]
        argv = shlex.split(example.replace("\\\n", " ").replace(".venv/bin/python", sys.executable))
        submitted = subprocess.run(  # noqa: PLW1510 (the exit status is asserted)
            argv,
            env={**os.environ, "REDIS_URL": redis_url},
            capture_output=True,
            text=True,
            timeout=60,
            cwd=ROOT,
        )
        assert submitted.returncode == 0, submitted.stderr
        assert json.loads(submitted.stdout)["status"] == "completed"
        assert "run.started" in submitted.stderr and "run.finished" in submitted.stderr
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    for freed in (port, policy_port, worker_port):  # the children are gone with it
        assert port_is_free("127.0.0.1", freed)


def test_up_reports_a_taken_port(redis_url: str) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = subprocess.run(
            [*HYPEREYES, "up", "--search-port", str(port), "--policy-port", str(free_port())],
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
        [*HYPEREYES, "up", "--search-port", str(free_port()), "--policy-port", str(free_port())],
        env={**os.environ, "REDIS_URL": f"redis://127.0.0.1:{free_port()}/0"},
        capture_output=True,
        check=False,
        text=True,
        timeout=60,
    )
    assert result.returncode != 0
    assert "is not reachable" in result.stderr
