#!/usr/bin/env bash
# Start real vLLM (CPU) serving the tiny Qwen3-VL checkpoint, in the background.
#
#   bash tests/vllm/serve.sh [--port 8011] [--pid-file FILE] [--log-file FILE]
#                            [--foreground] [-- EXTRA_VLLM_ARGS...]
#
# Prerequisites: tests/vllm/setup_env.sh (the env) and build_checkpoint.py (the
# checkpoint). Background mode (default) returns at once after writing the
# server's pid to --pid-file; poll http://127.0.0.1:PORT/health for readiness
# (30-40 s) and stop it with tests/vllm/stop.sh --pid-file FILE (or
# `kill -TERM -- -PID`: the server is started with setsid, so its pid is also its
# process-group id and the group includes vLLM's EngineCore child).
#
# Environment:
#   HYPEREYES_VLLM_ENV    venv from setup_env.sh (default ~/.cache/hypereyes/vllm-cpu-env)
#   HYPEREYES_VLLM_CACHE  cache root (default ~/.cache/hypereyes): checkpoint in
#                         tiny-qwen3-vl/, vLLM's compile/cache files in vllm-cache/
#   HYPEREYES_VLLM_MODEL  checkpoint dir (default $HYPEREYES_VLLM_CACHE/tiny-qwen3-vl)
#   HYPEREYES_VLLM_MAX_MODEL_LEN (default 8192)
#   HYPEREYES_VLLM_BLOCK_SIZE    KV block size (default 32; vLLM's CPU default is
#                         128, which leaves short test prompts without a single
#                         full block, so prefix-cache hits never show up)
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ENV_DIR="${HYPEREYES_VLLM_ENV:-$HOME/.cache/hypereyes/vllm-cpu-env}"
CACHE="${HYPEREYES_VLLM_CACHE:-$HOME/.cache/hypereyes}"
MODEL="${HYPEREYES_VLLM_MODEL:-$CACHE/tiny-qwen3-vl}"
MAX_MODEL_LEN="${HYPEREYES_VLLM_MAX_MODEL_LEN:-8192}"
BLOCK_SIZE="${HYPEREYES_VLLM_BLOCK_SIZE:-32}"
PORT=8011
PID_FILE=""
LOG_FILE=""
FOREGROUND=0
EXTRA=()

die() { printf '[serve] ERROR: %s\n' "$*" >&2; exit 1; }

while [[ $# -gt 0 ]]; do
  case "$1" in
    --port) PORT="$2"; shift 2 ;;
    --pid-file) PID_FILE="$2"; shift 2 ;;
    --log-file) LOG_FILE="$2"; shift 2 ;;
    --foreground) FOREGROUND=1; shift ;;
    --) shift; EXTRA=("$@"); break ;;
    -h|--help) sed -n '2,22p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) die "unknown argument: $1 (see --help)" ;;
  esac
done

PY="$ENV_DIR/bin/python"
[[ -x "$PY" ]] || die "no vLLM env at $ENV_DIR; run: bash $HERE/setup_env.sh"
[[ -f "$MODEL/config.json" && -f "$MODEL/model.safetensors" ]] \
  || die "no checkpoint at $MODEL; run: $PY $HERE/build_checkpoint.py"
[[ "$PORT" =~ ^[0-9]+$ ]] || die "--port must be a number"
PID_FILE="${PID_FILE:-$CACHE/vllm-$PORT.pid}"
LOG_FILE="${LOG_FILE:-$CACHE/vllm-$PORT.log}"
mkdir -p "$(dirname "$PID_FILE")" "$(dirname "$LOG_FILE")" "$CACHE/vllm-cache"

if [[ -f "$PID_FILE" ]] && kill -0 "$(cat "$PID_FILE")" 2>/dev/null; then
  die "a server from $PID_FILE is still running (pid $(cat "$PID_FILE")); stop it first"
fi
if (exec 3<>"/dev/tcp/127.0.0.1/$PORT") 2>/dev/null; then
  die "port $PORT on 127.0.0.1 is already in use"
fi

export VLLM_CACHE_ROOT="$CACHE/vllm-cache"
export VLLM_CPU_KVCACHE_SPACE="${VLLM_CPU_KVCACHE_SPACE:-1}"   # GiB of KV cache
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
export VLLM_NO_USAGE_STATS=1 DO_NOT_TRACK=1
export TOKENIZERS_PARALLELISM=false
export PYTHONUNBUFFERED=1

# `vllm serve` does not work here: the CLI looks up the distribution "vllm",
# but this one is named "vllm-cpu". The module entry point is equivalent.
# Like deploy/vllm/serve.sh: prefix caching, cached-token counts in `usage`, and
# vLLM's own sampling defaults (not generation_config.json). Images are capped by
# the checkpoint's processor config (<= 64 tokens each), not --mm-processor-kwargs.
CMD=(
  "$PY" -m vllm.entrypoints.openai.api_server
  --model "$MODEL"
  --served-model-name tiny-qwen3-vl
  --host 127.0.0.1 --port "$PORT"
  --max-model-len "$MAX_MODEL_LEN"
  --limit-mm-per-prompt '{"image": 8, "video": 0}'
  --block-size "$BLOCK_SIZE"
  --enable-prefix-caching
  --enable-prompt-tokens-details
  --generation-config vllm
  --enforce-eager
  --structured-outputs-config '{"backend":"xgrammar","disable_any_whitespace":true}'
  --seed 0
  "${EXTRA[@]}"
)

if [[ $FOREGROUND -eq 1 ]]; then
  echo "$$" > "$PID_FILE"
  exec "${CMD[@]}"
fi

: > "$LOG_FILE"
setsid "${CMD[@]}" >>"$LOG_FILE" 2>&1 < /dev/null &
PID=$!
echo "$PID" > "$PID_FILE"
echo "[serve] started vLLM pid $PID on http://127.0.0.1:$PORT (model $MODEL)"
echo "[serve] pid file $PID_FILE, log $LOG_FILE"
