# Configuration the services read from their environment (README, "Configuration").
# Shared by the gateway, the orchestrator and the search adapter; each reads the
# variables it knows and ignores the rest. No PORT or HOST here: each image sets its own.
# Secrets are not here: see secret.example.yaml.
apiVersion: v1
kind: ConfigMap
metadata:
  name: hypereyes-config
  labels:
    app.kubernetes.io/part-of: hypereyes
data:
  # Redis: the ExternalName Service in redis.yaml. The URL the services use, with the ACL
  # user's password (rediss:// for TLS, where the host name must match the certificate),
  # is in the hypereyes-redis Secret: it comes after this ConfigMap and wins.
  REDIS_URL: redis://redis:6379/0
  SEARCH_URL: http://search-adapter:8090
  # Where SerpAPI fetches the crops: the Ingress host (ingress.yaml), whose /v1/images/
  # reaches the adapter's public listener.
  PUBLIC_BASE_URL: https://hypereyes.example.com
  POLICY_URL: http://vllm:8000/v1
  # The name vLLM serves the checkpoint under (SERVED_MODEL_NAME in vllm-config).
  POLICY_MODEL: hypereyes-30b
  LOG_LEVEL: info
  ORCH_CONCURRENCY: "32"
  # Gateway processes per pod, one per core of its cpu limit (gateway.yaml: 1); the
  # autoscaler adds pods.
  GATEWAY_WORKERS: "1"
  # Traces: add an OpenTelemetry collector (deploy/otel/collector.yaml is its config) and
  # name it here, e.g. OTEL_EXPORTER_OTLP_ENDPOINT: http://otel-collector.observability:4318
---
# vLLM's settings, read by deploy/vllm/serve.sh (deploy/vllm/README.md says why each flag).
apiVersion: v1
kind: ConfigMap
metadata:
  name: vllm-config
  labels:
    app.kubernetes.io/part-of: hypereyes
    app.kubernetes.io/name: vllm
data:
  # A path on the vllm-models volume (copy the checkpoint there), or a hub id: it is then
  # downloaded into HF_HOME on the same volume at the first start.
  HYPEREYES_MODEL: /models/HyperEyes-30B
  SERVED_MODEL_NAME: hypereyes-30b
  # GPUs one server shards the model over: keep equal to nvidia.com/gpu in vllm.yaml.
  TENSOR_PARALLEL_SIZE: "1"
  HF_HOME: /models/huggingface
  # OTEL_EXPORTER_OTLP_TRACES_ENDPOINT: http://otel-collector.observability:4317
