"""GuideLLM (the vLLM project's benchmark tool) against the gateway's chat endpoint, as a
new user runs it: its OpenAI HTTP backend with its default validation on (it probes
`/health` first), ten requests one after another, a JSON report read back. GuideLLM lives
in a venv of its own (`make guidellm`: it needs torch); this tier is `make test-guidellm`."""

import json
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from hypereyes_harness.procs import ROOT
from hypereyes_harness.stack import Stack, stack

pytestmark = pytest.mark.guidellm
GUIDELLM = Path(os.environ.get("HYPEREYES_GUIDELLM", ROOT / ".tools/guidellm/bin/guidellm"))
REQUESTS = 10


@pytest.fixture(scope="module")
def hx() -> Iterator[Stack]:
    with stack() as running:
        yield running


def test_a_synchronous_guidellm_run_completes_every_request(hx: Stack, tmp_path: Path) -> None:
    if not GUIDELLM.exists():
        pytest.fail(f"no GuideLLM at {GUIDELLM}: `make guidellm` installs it")
    prompts = tmp_path / "prompts.jsonl"
    question = {"prompt": "Who commanded the Space Shuttle mission STS-93?"}
    prompts.write_text("".join(json.dumps(question) + "\n" for _ in range(REQUESTS + 2)))
    report = tmp_path / "report.json"
    backend = f"kind=openai_http,target={hx.gateway},model=hypereyes,api_key={hx.keys[0]}"
    argv = [str(GUIDELLM), "run", "--backend", backend, "--profile", "kind=synchronous"]
    argv += ["--constraint", f"kind=max_requests,count={REQUESTS}"]
    argv += ["--data", f"kind=json_file,path={prompts}"]
    argv += ["--output", f"kind=json,path={report}", "--disable-console-interactive"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "GUIDELLM__LOGGING__CONSOLE_LOG_LEVEL": "INFO"}
    done = subprocess.run(argv, capture_output=True, text=True, timeout=240, env=env, check=False)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]

    (benchmark,) = json.loads(report.read_text())["benchmarks"]
    requests = benchmark["requests"]
    assert len(requests["successful"]) == REQUESTS
    assert requests["errored"] == [] and requests["incomplete"] == []
    output = benchmark["metrics"]["output_token_count"]["successful"]
    assert output["count"] == REQUESTS and output["min"] > 0
