# Prometheus for the HyperEyes stack (docker-compose.yml mounts this folder at
# /etc/prometheus): every service's /metrics, and the policy server's.
#
# Targets are compose service names. The orchestrator runs as several replicas behind one
# name, so it is found by DNS (one target per replica, each scraped on its own) rather than
# as one static target that would land on a different replica at each scrape.
# policy-sim and vLLM both export vLLM's metric names (vllm:*), so both are job `policy`;
# the `server` label tells them apart. Only the one of the active compose profile exists,
# so the other target stays down: PolicyUnavailable fires only when no policy target is up.
#
#   promtool check config deploy/prometheus/prometheus.yml
#   promtool test rules deploy/prometheus/tests/*.yml
global:
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s

rule_files:
  - rules/hypereyes.yml

scrape_configs:
  - job_name: gateway
    metrics_path: /metrics
    static_configs:
      - targets: ["gateway:8080"]

  - job_name: orchestrator
    metrics_path: /metrics
    dns_sd_configs:
      - names: ["orchestrator"]
        type: A
        port: 8091
        refresh_interval: 30s

  - job_name: search-adapter
    metrics_path: /metrics
    static_configs:
      - targets: ["search-adapter:8090"]

  - job_name: policy
    metrics_path: /metrics
    static_configs:
      - targets: ["policy-sim:8000"]
        labels:
          server: policy-sim
      - targets: ["vllm:8000"]
        labels:
          server: vllm
