# HyperEyes Serve on one machine: the gateway, orchestrator workers (two), the search
# adapter, a policy server, Redis, and Prometheus, Grafana, the OpenTelemetry collector
# and Jaeger to watch them.
#
#   cp .env.example .env        # then set the four secrets it marks required
#   docker compose up -d --wait
#
# The policy server comes from a profile (COMPOSE_PROFILES in .env, `sim` there):
#   sim  policy-sim, the vLLM-compatible simulator (no GPU, no model)
#   gpu  vLLM serving the checkpoint HYPEREYES_MODEL with deploy/vllm/serve.sh:
#          POLICY_URL=http://vllm:8000/v1 POLICY_MODEL=hypereyes-30b \
#            docker compose --profile gpu up -d --wait
#        (a --profile flag replaces COMPOSE_PROFILES; set both variables in .env to keep it)
#
# What faces the outside binds to BIND_ADDRESS (127.0.0.1: this machine only; 0.0.0.0 to
# serve others): the gateway (8080) and the search adapter's public listener (8089, signed
# image links for SerpAPI, nothing else). The operator's tools bind to 127.0.0.1 always:
# Prometheus 9090, Grafana 3000, Jaeger 16686, OTLP 4317/4318. Redis (ACL user and
# password), the adapter's search API (8090), policy-sim and vLLM (8000, the service
# token) and the workers' /metrics (8091) stay on the compose network
# (docs/security.md). No secret is written here: every one comes from .env.
name: hypereyes

x-python-service: &python-service
  restart: unless-stopped
  # Nothing is written in the image (its bytecode is compiled); only /tmp, in memory.
  read_only: true
  tmpfs: [/tmp]
  healthcheck: &python-healthcheck
    interval: 10s
    timeout: 3s
    retries: 5
    start_period: 20s

services:
  redis:
    image: redis:7.4
    # Runs, checkpoints and the search cache live here: every write in the append-only
    # file on a volume, fsynced each second (a crash loses at most about a second). Only
    # the ACL user `hypereyes` gets in, with REDIS_PASSWORD (deploy/redis/start.sh).
    entrypoint: ["sh", "/deploy/redis/start.sh"]
    user: redis
    # It writes its data volume and, in memory, the ACL file in /tmp.
    read_only: true
    tmpfs: [/tmp]
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env (see .env.example)}
      # Never evicts (noeviction) within this, under the container's 1g (a rewrite of the
      # append-only file forks): size both for keys × GATEWAY_MAX_KEY_STORED_MB.
      REDIS_MAXMEMORY: ${REDIS_MAXMEMORY:-768mb}
    restart: unless-stopped
    volumes:
      - ./deploy/redis:/deploy/redis:ro
      - redis-data:/data
    healthcheck:
      test: ["CMD-SHELL", "REDISCLI_AUTH=\"$$REDIS_PASSWORD\" redis-cli -p \"$${REDIS_PORT:-6379}\" --user hypereyes ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 10
    deploy:
      resources:
        limits:
          cpus: "1"
          memory: 1g

  gateway:
    <<: *python-service
    build:
      context: .
      dockerfile: Dockerfile
      args:
        PACKAGE: hypereyes-gateway
        MODULE: hypereyes_gateway
        PORT: "8080"
    environment:
      REDIS_URL: redis://hypereyes:${REDIS_PASSWORD:?set REDIS_PASSWORD in .env (see .env.example)}@redis:6379/0
      OTEL_EXPORTER_OTLP_ENDPOINT: http://otel-collector:4318
      LOG_LEVEL: ${LOG_LEVEL:-info}
      # sha256 hex digests of the accepted keys: printf %s "$KEY" | sha256sum
      HYPEREYES_API_KEYS: ${HYPEREYES_API_KEYS:?set HYPEREYES_API_KEYS in .env (see .env.example)}
      # Processes on the one port, one per core of its cpus limit; its /metrics sums them.
      GATEWAY_WORKERS: ${GATEWAY_WORKERS:-1}
    ports:
      - ${BIND_ADDRESS:-127.0.0.1}:8080:8080
    healthcheck:
      <<: *python-healthcheck
      # Ready: Redis answers and at least one orchestrator worker is alive.
      test:
        - CMD
        - python
        - -c
        - import os, urllib.request; urllib.request.urlopen(f"http://127.0.0.1:{os.environ['PORT']}/readyz", timeout=2)
    depends_on:
      redis:
        condition: service_healthy
      orchestrator:
        condition: service_healthy
      otel-collector:
        condition: service_started
    deploy:
      resources:
        limits:
          cpus: "1"
          memory: 2g

  orchestrator:
    <<: *python-service
    build:
      context: .
      dockerfile: Dockerfile
      args:
        PACKAGE: hypereyes-orchestrator
        MODULE: hypereyes_orchestrator
        PORT: "8091"
    environment:
      REDIS_URL: redis://hypereyes:${REDIS_PASSWORD:?set REDIS_PASSWORD in .env (see .env.example)}@redis:6379/0
      OTEL_EXPORTER_OTLP_ENDPOINT: http://otel-collector:4318
      LOG_LEVEL: ${LOG_LEVEL:-info}
      POLICY_URL: ${POLICY_URL:-http://policy-sim:8000/v1}
      POLICY_MODEL: ${POLICY_MODEL:-hypereyes-policy-sim}
      SEARCH_URL: http://search-adapter:8090
      # Sent to the search adapter and the policy server, which require it.
      HYPEREYES_SERVICE_TOKEN: ${HYPEREYES_SERVICE_TOKEN:?set HYPEREYES_SERVICE_TOKEN in .env (see .env.example)}
      ORCH_CONCURRENCY: ${ORCH_CONCURRENCY:-32}
    # /healthz, /readyz and /metrics; not published (several replicas), Prometheus finds
    # each replica by DNS and scrapes it here.
    expose:
      - "8091"
    # Runs are drained for ORCH_DRAIN_TIMEOUT_S (30 s) on SIGTERM before they are handed on.
    stop_grace_period: 45s
    healthcheck:
      <<: *python-healthcheck
      test:
        - CMD
        - python
        - -c
        - import os, urllib.request; urllib.request.urlopen(f"http://127.0.0.1:{os.environ['PORT']}/readyz", timeout=2)
    depends_on:
      redis:
        condition: service_healthy
      search-adapter:
        condition: service_healthy
      # Only the policy server of the active profile runs: the other is not required.
      policy-sim:
        condition: service_healthy
        required: false
      vllm:
        condition: service_healthy
        required: false
      otel-collector:
        condition: service_started
    deploy:
      replicas: ${ORCHESTRATOR_REPLICAS:-2}
      resources:
        limits:
          cpus: "2"
          memory: 2g

  search-adapter:
    <<: *python-service
    build:
      context: .
      dockerfile: Dockerfile
      args:
        PACKAGE: hypereyes-search
        MODULE: hypereyes_search
        PORT: "8090"
        PUBLIC_PORT: "8089"
        EXTRAS: server
    environment:
      REDIS_URL: redis://hypereyes:${REDIS_PASSWORD:?set REDIS_PASSWORD in .env (see .env.example)}@redis:6379/0
      OTEL_EXPORTER_OTLP_ENDPOINT: http://otel-collector:4318
      LOG_LEVEL: ${LOG_LEVEL:-info}
      SEARCH_CACHE_MODE: ${SEARCH_CACHE_MODE:-normal}
      # Required of every caller of /v1/search.
      HYPEREYES_SERVICE_TOKEN: ${HYPEREYES_SERVICE_TOKEN:?set HYPEREYES_SERVICE_TOKEN in .env (see .env.example)}
      # Unset (the local demo corpus) unless .env sets them; an empty value would be refused.
      SERPAPI_API_KEY:
      SEARCH_URL_SIGNING_KEY:
      PUBLIC_BASE_URL:
    # The search API (8090) stays on the compose network; published is only the public
    # listener: signed image links, for SerpAPI to fetch (PUBLIC_BASE_URL names it).
    expose:
      - "8090"
    ports:
      - ${BIND_ADDRESS:-127.0.0.1}:8089:8089
    healthcheck:
      <<: *python-healthcheck
      test:
        - CMD
        - python
        - -c
        - import os, urllib.request; urllib.request.urlopen(f"http://127.0.0.1:{os.environ['PORT']}/readyz", timeout=2)
    depends_on:
      redis:
        condition: service_healthy
      otel-collector:
        condition: service_started
    deploy:
      resources:
        limits:
          cpus: "1"
          memory: 1g

  policy-sim:
    <<: *python-service
    profiles: [sim]
    build:
      context: .
      dockerfile: Dockerfile
      args:
        PACKAGE: hypereyes-policy-sim
        MODULE: hypereyes_policy_sim
        PORT: "8000"
        HEALTH: /health
    environment:
      LOG_LEVEL: ${LOG_LEVEL:-info}
      OTEL_EXPORTER_OTLP_ENDPOINT: http://otel-collector:4318
      # Serves the model name the orchestrator asks for.
      SIM_SERVED_MODEL: ${POLICY_MODEL:-hypereyes-policy-sim}
      # Required of every caller, as vLLM's --api-key.
      HYPEREYES_SERVICE_TOKEN: ${HYPEREYES_SERVICE_TOKEN:?set HYPEREYES_SERVICE_TOKEN in .env (see .env.example)}
    expose:
      - "8000"
    healthcheck:
      <<: *python-healthcheck
      test:
        - CMD
        - python
        - -c
        - import os, urllib.request; urllib.request.urlopen(f"http://127.0.0.1:{os.environ['PORT']}/health", timeout=2)
    deploy:
      resources:
        limits:
          cpus: "1"
          memory: 512m

  vllm:
    profiles: [gpu]
    image: vllm/vllm-openai:v0.18.0
    restart: unless-stopped
    # The image's entrypoint is `vllm serve`; serve.sh builds that command line itself.
    entrypoint: ["/bin/bash", "/deploy/vllm/serve.sh"]
    environment:
      # A hub id (downloaded into the huggingface-cache volume) or a path in the container;
      # for a local checkpoint add a bind mount in docker-compose.override.yml.
      HYPEREYES_MODEL: ${HYPEREYES_MODEL:-}
      SERVED_MODEL_NAME: ${SERVED_MODEL_NAME:-hypereyes-30b}
      TENSOR_PARALLEL_SIZE: ${TENSOR_PARALLEL_SIZE:-1}
      # vLLM exports its spans over OTLP/gRPC.
      OTEL_EXPORTER_OTLP_TRACES_ENDPOINT: http://otel-collector:4317
      OTEL_EXPORTER_OTLP_TRACES_INSECURE: "true"
      OTEL_SERVICE_NAME: vllm
      HF_TOKEN:
      # serve.sh passes it as --api-key: the OpenAI API needs it (vLLM leaves its other
      # routes open, so vLLM is not published).
      HYPEREYES_SERVICE_TOKEN: ${HYPEREYES_SERVICE_TOKEN:?set HYPEREYES_SERVICE_TOKEN in .env (see .env.example)}
    volumes:
      - ./deploy/vllm:/deploy/vllm:ro
      - huggingface-cache:/root/.cache/huggingface
    expose:
      - "8000"
    # PyTorch's tensor-parallel workers share memory through /dev/shm.
    shm_size: 16gb
    healthcheck:
      test:
        - CMD
        - python3
        - -c
        - import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=5)
      interval: 15s
      timeout: 5s
      retries: 5
      # Downloading and loading the weights takes minutes.
      start_period: 30m
      start_interval: 10s
    deploy:
      resources:
        limits:
          memory: 96g
        reservations:
          devices:
            # Every GPU of the machine (for TENSOR_PARALLEL_SIZE > 1); pin some with
            # device_ids in docker-compose.override.yml.
            - driver: nvidia
              count: all
              capabilities: [gpu]

  prometheus:
    image: prom/prometheus:v3.5.0
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
      # k6 load tests (make loadtest --prometheus-url …) write their results here.
      - --web.enable-remote-write-receiver
    volumes:
      - ./deploy/prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports:
      - 127.0.0.1:9090:9090
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 10s
      timeout: 3s
      retries: 5
    deploy:
      resources:
        limits:
          cpus: "1"
          memory: 1g

  grafana:
    image: grafana/grafana:12.1.1
    restart: unless-stopped
    environment:
      GF_SECURITY_ADMIN_USER: ${GRAFANA_ADMIN_USER:-admin}
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD in .env (see .env.example)}
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_ANALYTICS_REPORTING_ENABLED: "false"
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - 127.0.0.1:3000:3000
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:3000/api/health"]
      interval: 10s
      timeout: 3s
      retries: 5
    depends_on:
      prometheus:
        condition: service_healthy
    deploy:
      resources:
        limits:
          cpus: "1"
          memory: 512m

  otel-collector:
    image: otel/opentelemetry-collector-contrib:0.139.0
    restart: unless-stopped
    command: ["--config=/etc/otelcol-contrib/config.yaml"]
    volumes:
      - ./deploy/otel/collector.yaml:/etc/otelcol-contrib/config.yaml:ro
    # OTLP from processes outside compose too (e.g. `make up` with
    # OTEL_EXPORTER_OTLP_ENDPOINT=http://127.0.0.1:4318).
    ports:
      - 127.0.0.1:4317:4317
      - 127.0.0.1:4318:4318
    depends_on:
      jaeger:
        condition: service_started
    deploy:
      resources:
        limits:
          cpus: "1"
          memory: 512m

  jaeger:
    # Jaeger v2 all-in-one (in-memory storage): OTLP on 4317/4318, the UI on 16686.
    image: jaegertracing/jaeger:2.11.0
    restart: unless-stopped
    ports:
      - 127.0.0.1:16686:16686
    deploy:
      resources:
        limits:
          cpus: "1"
          memory: 1g

volumes:
  redis-data:
  prometheus-data:
  grafana-data:
  huggingface-cache:
