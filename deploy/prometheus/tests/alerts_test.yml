# Unit tests of the alerts: promtool test rules deploy/prometheus/tests/*.yml
#
# Each alert fires on its failure and stays quiet while pending (before its `for`) and when
# the stack is healthy. promtool compares annotations exactly, templates rendered.
rule_files:
  - ../rules/hypereyes.yml

evaluation_interval: 1m

tests:
  # --- NoOrchestratorWorker -------------------------------------------------------------
  - name: NoOrchestratorWorker — the only worker is down
    interval: 1m
    input_series:
      - series: 'up{job="orchestrator",instance="orchestrator:8091"}'
        values: '1 1 0x10'
      - series: 'hypereyes_runs_active{job="orchestrator",instance="orchestrator:8091"}'
        values: '3 3 stale'
    alert_rule_test:
      - alertname: NoOrchestratorWorker
        eval_time: 1m
        exp_alerts: []
      - alertname: NoOrchestratorWorker
        eval_time: 3m  # pending since 2m
        exp_alerts: []
      - alertname: NoOrchestratorWorker
        eval_time: 5m
        exp_alerts: &no_worker
          - exp_labels:
              severity: critical
              service: orchestrator
            exp_annotations:
              summary: "No orchestrator worker is up"
              description: >-
                For 2 minutes no orchestrator worker has answered its scrape with its run metrics
                (up{job="orchestrator"} is 0 or missing, or hypereyes_runs_active is absent).
                Runs are still accepted by the gateway and queue up in Redis, but nothing executes
                them. Look at the worker containers (docker compose ps orchestrator, docker compose
                logs orchestrator), their /readyz (can they reach Redis?) and the targets page of
                this Prometheus for job orchestrator.

  - name: NoOrchestratorWorker — a target answers, but without the run metrics
    interval: 1m
    input_series:
      - series: 'up{job="orchestrator",instance="orchestrator:8091"}'
        values: '1x10'
    alert_rule_test:
      - alertname: NoOrchestratorWorker
        eval_time: 3m
        exp_alerts: *no_worker

  - name: NoOrchestratorWorker — quiet while one of two workers is up
    interval: 1m
    input_series:
      - series: 'up{job="orchestrator",instance="a"}'
        values: '1x10'
      - series: 'hypereyes_runs_active{job="orchestrator",instance="a"}'
        values: '0x10'
      - series: 'up{job="orchestrator",instance="b"}'
        values: '0x10'
    alert_rule_test:
      - alertname: NoOrchestratorWorker
        eval_time: 10m
        exp_alerts: []

  # --- QueueBacklogGrowing --------------------------------------------------------------
  - name: QueueBacklogGrowing — the backlog grows by 10 runs a minute
    interval: 1m
    input_series:
      # Every worker reports the same backlog (it is the stream's); max() counts it once.
      - series: 'hypereyes_run_queue_backlog{job="orchestrator",instance="a"}'
        values: '0+10x30'
      - series: 'hypereyes_run_queue_backlog{job="orchestrator",instance="b"}'
        values: '0+10x30'
    alert_rule_test:
      - alertname: QueueBacklogGrowing
        eval_time: 5m  # 50: not above the threshold yet
        exp_alerts: []
      - alertname: QueueBacklogGrowing
        eval_time: 9m  # pending since 6m
        exp_alerts: []
      - alertname: QueueBacklogGrowing
        eval_time: 15m
        exp_alerts:
          - exp_labels:
              severity: warning
              service: orchestrator
            exp_annotations:
              summary: "150 runs wait for a worker, and the backlog keeps growing"
              description: >-
                hypereyes_run_queue_backlog (runs submitted and not yet delivered to any worker) is
                150, above 50, and has grown over the last 10 minutes: the workers are
                all busy (ORCH_CONCURRENCY runs each) and don't keep up with submissions. Add
                workers, or look for runs that take longer than usual
                (hypereyes:run_duration_seconds:p95_5m, slow policy or search), and at the
                gateway's submission rate (hypereyes_gateway_runs_submitted_total).

  - name: QueueBacklogGrowing — quiet for a large but steady backlog, and a small growing one
    interval: 1m
    input_series:
      - series: 'hypereyes_run_queue_backlog{job="orchestrator",instance="a"}'
        values: '80x30'
      - series: 'hypereyes_run_queue_backlog{job="orchestrator",instance="b"}'
        values: '0+1x30'
    alert_rule_test:
      - alertname: QueueBacklogGrowing
        eval_time: 30m
        exp_alerts: []

  # --- SearchSaturated ------------------------------------------------------------------
  - name: SearchSaturated — two replicas hold all 64 slots
    interval: 1m
    input_series:
      - series: 'hypereyes_search_inflight_requests{job="search-adapter",instance="a"}'
        values: '40x10'
      - series: 'hypereyes_search_inflight_requests{job="search-adapter",instance="b"}'
        values: '24x10'
      - series: 'hypereyes_search_inflight_limit{job="search-adapter",instance="a"}'
        values: '64x10'
      - series: 'hypereyes_search_inflight_limit{job="search-adapter",instance="b"}'
        values: '64x10'
    alert_rule_test:
      - alertname: SearchSaturated
        eval_time: 4m
        exp_alerts: []
      - alertname: SearchSaturated
        eval_time: 6m
        exp_alerts:
          - exp_labels:
              severity: warning
              service: search-adapter
            exp_annotations:
              summary: "Search upstream requests have been at the in-flight cap for 5 minutes"
              description: >-
                The search adapters have had as many upstream requests in flight as the shared cap
                allows (SEARCH_MAX_INFLIGHT, hypereyes_search_inflight_limit) for 5 minutes, so new
                searches queue (hypereyes_search_queue_length, hypereyes_search_queue_wait_seconds)
                and time out as overloaded. Look at the upstream's latency
                (hypereyes_search_upstream_duration_seconds), the cache hit ratio
                (hypereyes:search_cache_hit:ratio_rate5m), and whether the upstream plan allows a
                higher cap.

  - name: SearchSaturated — quiet below the cap, and when the cap is reached only briefly
    interval: 1m
    input_series:
      - series: 'hypereyes_search_inflight_requests{job="search-adapter",instance="a"}'
        values: '48x4 64x3 63 64x3'
      - series: 'hypereyes_search_inflight_limit{job="search-adapter",instance="a"}'
        values: '64x12'
    alert_rule_test:
      - alertname: SearchSaturated
        eval_time: 12m
        exp_alerts: []

  # --- SearchUpstreamErrors -------------------------------------------------------------
  - name: SearchUpstreamErrors — 10% of serpapi attempts time out
    interval: 1m
    input_series:
      - series: 'hypereyes_search_upstream_duration_seconds_count{job="search-adapter",instance="a",backend="serpapi",kind="text",outcome="ok"}'
        values: '0+540x20'
      - series: 'hypereyes_search_upstream_duration_seconds_count{job="search-adapter",instance="a",backend="serpapi",kind="text",outcome="upstream_timeout"}'
        values: '0+60x20'
    alert_rule_test:
      - alertname: SearchUpstreamErrors
        eval_time: 8m  # pending since 1m
        exp_alerts: []
      - alertname: SearchUpstreamErrors
        eval_time: 15m
        exp_alerts:
          - exp_labels:
              severity: warning
              service: search-adapter
              backend: serpapi
            exp_annotations:
              summary: "10% of upstream search requests to serpapi fail"
              description: >-
                For 10 minutes more than 5% of the search adapter's upstream requests to backend
                serpapi have failed (10% over the last 5
                minutes). hypereyes_search_upstream_duration_seconds_count by outcome tells
                timeouts, unavailability (5xx, 429) and bad answers apart; check the upstream's
                status page and quota, the adapter's log, and hypereyes_search_breaker_open (the
                circuit breaker fails searches fast while it is open).

  - name: SearchUpstreamErrors — quiet at 1% errors, and with no errors at all
    interval: 1m
    input_series:
      - series: 'hypereyes_search_upstream_duration_seconds_count{job="search-adapter",instance="a",backend="serpapi",kind="text",outcome="ok"}'
        values: '0+594x20'
      - series: 'hypereyes_search_upstream_duration_seconds_count{job="search-adapter",instance="a",backend="serpapi",kind="text",outcome="upstream_error"}'
        values: '0+6x20'
      - series: 'hypereyes_search_upstream_duration_seconds_count{job="search-adapter",instance="b",backend="other",kind="image",outcome="ok"}'
        values: '0+60x20'
    alert_rule_test:
      - alertname: SearchUpstreamErrors
        eval_time: 20m
        exp_alerts: []

  # --- PolicyUnavailable ----------------------------------------------------------------
  - name: PolicyUnavailable — the only policy server is down
    interval: 1m
    input_series:
      - series: 'up{job="policy",instance="policy-sim:8000",server="policy-sim"}'
        values: '1 0x10'
      - series: 'up{job="policy",instance="vllm:8000",server="vllm"}'
        values: '0x10'
    alert_rule_test:
      - alertname: PolicyUnavailable
        eval_time: 2m
        exp_alerts: []
      - alertname: PolicyUnavailable
        eval_time: 4m
        exp_alerts: &policy_down
          - exp_labels:
              severity: critical
              service: policy
            exp_annotations:
              summary: "The policy server is unavailable"
              description: >-
                For 2 minutes either no policy server (job policy: policy-sim or vLLM) has answered
                its scrape, or runs have been failing while not one policy call returned. Every run
                needs the policy, so runs fail (hypereyes_runs_total{status="failed"}). Look at the
                policy container (docker compose ps/logs policy-sim or vllm: out of GPU memory, a
                model still loading), at its /health, and at the workers' POLICY_URL and
                POLICY_MODEL.

  - name: PolicyUnavailable — the server answers its scrape, but runs fail without a policy call
    interval: 1m
    input_series:
      - series: 'up{job="policy",instance="vllm:8000",server="vllm"}'
        values: '1x10'
      - series: 'hypereyes_runs_total{job="orchestrator",instance="orchestrator:8091",status="completed"}'
        values: '40x10'
      - series: 'hypereyes_runs_total{job="orchestrator",instance="orchestrator:8091",status="failed"}'
        values: '0+6x10'
      - series: 'hypereyes_turn_policy_duration_seconds_count{job="orchestrator",instance="orchestrator:8091"}'
        values: '120x10'
    alert_rule_test:
      - alertname: PolicyUnavailable
        eval_time: 2m
        exp_alerts: []
      - alertname: PolicyUnavailable
        eval_time: 5m
        exp_alerts: *policy_down

  - name: PolicyUnavailable — quiet with policy-sim up and no vLLM deployed, runs answered
    interval: 1m
    input_series:
      - series: 'up{job="policy",instance="policy-sim:8000",server="policy-sim"}'
        values: '1x10'
      - series: 'up{job="policy",instance="vllm:8000",server="vllm"}'
        values: '0x10'
      - series: 'hypereyes_runs_total{job="orchestrator",instance="orchestrator:8091",status="completed"}'
        values: '0+50x10'
      - series: 'hypereyes_runs_total{job="orchestrator",instance="orchestrator:8091",status="failed"}'
        values: '0+1x10'
      - series: 'hypereyes_turn_policy_duration_seconds_count{job="orchestrator",instance="orchestrator:8091"}'
        values: '0+150x10'
    alert_rule_test:
      - alertname: PolicyUnavailable
        eval_time: 10m
        exp_alerts: []

  # --- GatewayErrors --------------------------------------------------------------------
  - name: GatewayErrors — 10% of API requests answer 5xx
    interval: 1m
    input_series:
      - series: 'hypereyes_gateway_requests_total{job="gateway",instance="gateway:8080",route="/v1/ask",code="200"}'
        values: '0+540x20'
      - series: 'hypereyes_gateway_requests_total{job="gateway",instance="gateway:8080",route="/v1/ask",code="503"}'
        values: '0+60x20'
    alert_rule_test:
      - alertname: GatewayErrors
        eval_time: 4m  # pending since 1m
        exp_alerts: []
      - alertname: GatewayErrors
        eval_time: 10m
        exp_alerts:
          - exp_labels:
              severity: critical
              service: gateway
            exp_annotations:
              summary: "10% of gateway API requests answer 5xx"
              description: >-
                For 5 minutes more than 5% of the gateway's API requests have answered with a 5xx
                status (10% over the last 5 minutes). See which route
                and code in hypereyes_gateway_requests_total, then the gateway's log: 503s usually
                mean Redis is unreachable (the gateway's /readyz), 504s runs that outlive the
                request's wait, 500s a bug.

  - name: GatewayErrors — quiet when only /readyz answers 503 and the API 4xx
    interval: 1m
    input_series:
      - series: 'hypereyes_gateway_requests_total{job="gateway",instance="gateway:8080",route="/v1/ask",code="200"}'
        values: '0+100x20'
      - series: 'hypereyes_gateway_requests_total{job="gateway",instance="gateway:8080",route="/v1/ask",code="429"}'
        values: '0+100x20'
      - series: 'hypereyes_gateway_requests_total{job="gateway",instance="gateway:8080",route="/readyz",code="503"}'
        values: '0+100x20'
    alert_rule_test:
      - alertname: GatewayErrors
        eval_time: 20m
        exp_alerts: []

  # --- RunsFailing ----------------------------------------------------------------------
  - name: RunsFailing — a fifth of the runs time out
    interval: 1m
    input_series:
      - series: 'hypereyes_runs_total{job="orchestrator",instance="orchestrator:8091",status="completed"}'
        values: '0+48x20'
      - series: 'hypereyes_runs_total{job="orchestrator",instance="orchestrator:8091",status="timeout"}'
        values: '0+12x20'
      - series: 'hypereyes_turn_policy_duration_seconds_count{job="orchestrator",instance="orchestrator:8091"}'
        values: '0+150x20'
      - series: 'up{job="policy",instance="policy-sim:8000",server="policy-sim"}'
        values: '1x20'
    alert_rule_test:
      - alertname: RunsFailing
        eval_time: 10m  # pending since 1m
        exp_alerts: []
      - alertname: RunsFailing
        eval_time: 12m
        exp_alerts:
          - exp_labels:
              severity: warning
              service: orchestrator
            exp_annotations:
              summary: "20% of runs end failed or timed out"
              description: >-
                Over the last 5 minutes 20% of finished runs ended
                with status failed or timeout (threshold 10%, for 10m). The run's error says why:
                look at the orchestrator's log and at hypereyes_runs_total by status; timeouts
                usually follow slow policy calls (hypereyes_turn_policy_duration_seconds) or a
                saturated search adapter, failures a policy that is down (PolicyUnavailable) or
                input images gone from the image store.
      # Timed-out runs made policy calls, and the policy server is up: not a policy outage.
      - alertname: PolicyUnavailable
        eval_time: 12m
        exp_alerts: []

  # --- RedisFull ------------------------------------------------------------------------
  - name: RedisFull — writes refused at maxmemory, then room again
    interval: 1m
    input_series:
      - series: 'hypereyes_gateway_rejections_total{job="gateway",instance="a",reason="store_full"}'
        values: '0x5 4x15'
      - series: 'hypereyes_gateway_rejections_total{job="gateway",instance="a",reason="unavailable"}'
        values: '0x5 9x20'
    alert_rule_test:
      - alertname: RedisFull
        eval_time: 4m
        exp_alerts: []
      - alertname: RedisFull
        eval_time: 8m
        exp_alerts:
          - exp_labels:
              severity: critical
              service: gateway
            exp_annotations:
              summary: "Redis is full: 4 requests refused in 5 minutes"
              description: >-
                Redis reached its maxmemory and, as it must for the run store, evicts nothing:
                writes fail and the gateway answers 503 with Retry-After. Raise REDIS_MAXMEMORY
                (and the memory Redis may use), or lower GATEWAY_MAX_KEY_STORED_MB, which bounds
                what each API key stores (docs/operations.md#redis-memory).
      - alertname: RedisFull
        eval_time: 20m
        exp_alerts: []

  # --- ServiceTokenRefused --------------------------------------------------------------
  - name: ServiceTokenRefused — a caller without the token, then quiet again
    interval: 1m
    input_series:
      - series: 'hypereyes_service_auth_refused_total{job="search-adapter",instance="a",reason="missing"}'
        values: '0x5 3x15'
      - series: 'hypereyes_service_auth_refused_total{job="search-adapter",instance="b",reason="wrong"}'
        values: '0x20'
    alert_rule_test:
      - alertname: ServiceTokenRefused
        eval_time: 4m
        exp_alerts: []
      - alertname: ServiceTokenRefused
        eval_time: 8m
        exp_alerts:
          - exp_labels:
              severity: warning
              service: security
              job: search-adapter
            exp_annotations:
              summary: "search-adapter refused 3 calls without a valid service token"
              description: >-
                In the last 5 minutes search-adapter refused calls to its internal API for a
                missing or wrong service token (hypereyes_service_auth_refused_total by reason).
                Our own services send it, so either one of them has a different
                HYPEREYES_SERVICE_TOKEN (a rotation half done: see docs/security.md) or something
                else inside the network is calling the search API or the policy. Compare the
                token on every pod, and look at the NetworkPolicies.
      - alertname: ServiceTokenRefused
        eval_time: 15m
        exp_alerts: []
