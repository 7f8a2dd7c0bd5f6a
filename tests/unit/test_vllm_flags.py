"""deploy/vllm/serve.sh: the flags vLLM gets agree with what the orchestrator sends."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hypereyes.images import DEFAULT_MAX_VISUAL_TOKENS, QWEN3_VL_PIXELS_PER_TOKEN_SIDE
from hypereyes_api.runs import RunOptions

pytestmark = pytest.mark.procs  # deploy/vllm/serve.sh, run against a stand-in vllm

SERVE = Path(__file__).parents[2] / "deploy/vllm/serve.sh"


def serve(tmp_path: Path, **env: str) -> dict[str, str | None]:
    """Run the script with a stand-in for `vllm` that records its arguments."""
    stand_in = tmp_path / "vllm"
    stand_in.write_text(f"#!{sys.executable}\nimport json, sys\nprint(json.dumps(sys.argv[1:]))\n")
    stand_in.chmod(0o755)
    result = subprocess.run(
        ["bash", str(SERVE)],
        env={"PATH": os.environ["PATH"], "VLLM_BIN": str(stand_in), **env},
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    args = json.loads(result.stdout)
    assert args[:2] == ["serve", env["HYPEREYES_MODEL"]]
    parsed: dict[str, str | None] = {}
    rest = args[2:]
    for i, arg in enumerate(rest):
        if arg.startswith("--"):
            value = rest[i + 1] if i + 1 < len(rest) and not rest[i + 1].startswith("--") else None
            parsed[arg] = value
    return parsed


def test_one_gpu_flags_match_the_orchestrators_limits(tmp_path: Path) -> None:
    flags = serve(tmp_path, HYPEREYES_MODEL="/models/hypereyes")
    options = RunOptions()
    assert int(flags["--max-model-len"] or 0) >= options.max_context_tokens
    assert json.loads(flags["--limit-mm-per-prompt"] or "") == {
        "image": options.max_images,
        "video": 0,
    }
    size = json.loads(flags["--mm-processor-kwargs"] or "")["size"]
    assert size["longest_edge"] == DEFAULT_MAX_VISUAL_TOKENS * QWEN3_VL_PIXELS_PER_TOKEN_SIDE**2
    for flag in ("--enable-prefix-caching", "--enable-prompt-tokens-details"):
        assert flag in flags
    assert flags["--tensor-parallel-size"] == "1" and "--mm-encoder-tp-mode" not in flags
    assert "--otlp-traces-endpoint" not in flags


def test_four_gpus_and_tracing(tmp_path: Path) -> None:
    flags = serve(
        tmp_path,
        HYPEREYES_MODEL="/models/hypereyes",
        TENSOR_PARALLEL_SIZE="4",
        OTEL_EXPORTER_OTLP_TRACES_ENDPOINT="http://otel-collector:4317",
        SERVED_MODEL_NAME="hx",
    )
    assert flags["--tensor-parallel-size"] == "4" and flags["--mm-encoder-tp-mode"] == "data"
    assert flags["--otlp-traces-endpoint"] == "http://otel-collector:4317"
    assert flags["--served-model-name"] == "hx"


def test_a_missing_model_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(AssertionError, match="set HYPEREYES_MODEL"):
        serve(tmp_path, HYPEREYES_MODEL="")


def test_the_service_token_is_vllms_api_key_each_of_a_rotation(tmp_path: Path) -> None:
    assert "--api-key" not in serve(tmp_path, HYPEREYES_MODEL="/models/hypereyes")
    stand_in = tmp_path / "vllm"  # made by `serve` above
    env = {
        "PATH": os.environ["PATH"],
        "VLLM_BIN": str(stand_in),
        "HYPEREYES_MODEL": "/m",
        "HYPEREYES_SERVICE_TOKEN": "hx-token-new-0123456789,hx-token-old-0123456789",
    }
    result = subprocess.run(
        ["bash", str(SERVE)], env=env, capture_output=True, text=True, check=True
    )
    args = json.loads(result.stdout)
    at = args.index("--api-key")
    assert args[at + 1 : at + 3] == ["hx-token-new-0123456789", "hx-token-old-0123456789"]
