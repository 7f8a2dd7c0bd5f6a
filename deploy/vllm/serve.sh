#!/usr/bin/env bash
# Serve the HyperEyes policy with vLLM's OpenAI server. Why each flag: README.md here.
#
#   HYPEREYES_MODEL=/models/HyperEyes-30B ./serve.sh                  # one GPU
#   HYPEREYES_MODEL=/models/HyperEyes-30B TENSOR_PARALLEL_SIZE=4 ./serve.sh
#
# Environment: HYPEREYES_MODEL (required: a local path or a hub id), SERVED_MODEL_NAME
# (what POLICY_MODEL names; default hypereyes-30b), TENSOR_PARALLEL_SIZE (1), PORT (8000),
# MAX_MODEL_LEN (40960), GPU_MEMORY_UTILIZATION (0.90), OTEL_EXPORTER_OTLP_TRACES_ENDPOINT
# (optional), HYPEREYES_SERVICE_TOKEN (the --api-key clients must send; comma-separated
# during a rotation), VLLM_BIN (vllm; tests set it to a stand-in that prints its arguments).
set -euo pipefail

: "${HYPEREYES_MODEL:?set HYPEREYES_MODEL to the checkpoint (a path or a hub id)}"
tp="${TENSOR_PARALLEL_SIZE:-1}"

# Qwen3-VL: 16 px patches merged 2×2, so one visual token per 32×32 px; 1,200 tokens is
# 1,228,800 pixels. Its processor takes pixel budgets as size.longest_edge/shortest_edge
# (max_pixels is ignored).
max_pixels=$((1200 * 32 * 32))

args=(
  serve "$HYPEREYES_MODEL"
  --served-model-name "${SERVED_MODEL_NAME:-hypereyes-30b}"
  --host 0.0.0.0
  --port "${PORT:-8000}"
  --tensor-parallel-size "$tp"
  --max-model-len "${MAX_MODEL_LEN:-40960}"
  --gpu-memory-utilization "${GPU_MEMORY_UTILIZATION:-0.90}"
  --limit-mm-per-prompt '{"image": 50, "video": 0}'
  --mm-processor-kwargs "{\"size\": {\"longest_edge\": $max_pixels, \"shortest_edge\": 4096}}"
  --mm-processor-cache-gb 4
  --enable-prefix-caching
  --enable-prompt-tokens-details
  --generation-config vllm
)
if ((tp > 1)); then
  # Shard the ViT by data, not by tensor: it is small, and tensor-parallel all-reduces
  # would cost more than they save (vLLM's Qwen3-VL recipe).
  args+=(--mm-encoder-tp-mode data --enable-expert-parallel)
fi
if [[ -n "${HYPEREYES_SERVICE_TOKEN:-}" ]]; then
  # The OpenAI API needs the service token (during a rotation each of several). vLLM
  # checks it under /v1 only and leaves its other routes open: keep vLLM unpublished,
  # behind the NetworkPolicy (docs/security.md).
  IFS=, read -ra tokens <<< "$HYPEREYES_SERVICE_TOKEN"
  args+=(--api-key "${tokens[@]}")
fi
if [[ -n "${OTEL_EXPORTER_OTLP_TRACES_ENDPOINT:-}" ]]; then
  args+=(--otlp-traces-endpoint "$OTEL_EXPORTER_OTLP_TRACES_ENDPOINT")
fi
exec "${VLLM_BIN:-vllm}" "${args[@]}"
