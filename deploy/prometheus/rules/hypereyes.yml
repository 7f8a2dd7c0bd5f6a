# Recording and alerting rules of the HyperEyes stack, one group per part of it. Within a
# group rules are evaluated in order, so each group's alerts read the recordings made just
# before them in the same evaluation.
#
# Recorded series are named hypereyes:<what>:<window>: avg5m is a histogram's mean over 5
# minutes (rate of _sum over rate of _count), p50_5m/p95_5m its quantiles from the
# buckets' 5-minute rates (interpolated within a bucket: runs of exactly 2 rounds give a
# p50 of 1.5), ratio_rate5m a ratio of two 5-minute rates, ratio a ratio of gauges now.
# Labels with a value that appears only after its first use (a status, an outcome) are
# matched with `or … * 0`, so a ratio reads 0, not nothing, before the first error.
#
# Test: promtool test rules deploy/prometheus/tests/*.yml

groups:
  - name: hypereyes-runs
    rules:
      - record: hypereyes:runs_finished:rate5m
        expr: sum(rate(hypereyes_runs_total[5m]))

      - record: hypereyes:run_duration_seconds:avg5m
        expr: >
          sum(rate(hypereyes_run_duration_seconds_sum[5m]))
          / sum(rate(hypereyes_run_duration_seconds_count[5m]))
      - record: hypereyes:run_duration_seconds:p50_5m
        expr: histogram_quantile(0.5, sum by (le) (rate(hypereyes_run_duration_seconds_bucket[5m])))
      - record: hypereyes:run_duration_seconds:p95_5m
        expr: histogram_quantile(0.95, sum by (le) (rate(hypereyes_run_duration_seconds_bucket[5m])))

      - record: hypereyes:run_tool_rounds:avg5m
        expr: >
          sum(rate(hypereyes_run_tool_rounds_sum[5m]))
          / sum(rate(hypereyes_run_tool_rounds_count[5m]))
      - record: hypereyes:run_tool_rounds:p50_5m
        expr: histogram_quantile(0.5, sum by (le) (rate(hypereyes_run_tool_rounds_bucket[5m])))
      - record: hypereyes:run_tool_rounds:p95_5m
        expr: histogram_quantile(0.95, sum by (le) (rate(hypereyes_run_tool_rounds_bucket[5m])))

      - record: hypereyes:run_tool_invocations:avg5m
        expr: >
          sum(rate(hypereyes_run_tool_invocations_sum[5m]))
          / sum(rate(hypereyes_run_tool_invocations_count[5m]))
      - record: hypereyes:run_tool_invocations:p50_5m
        expr: histogram_quantile(0.5, sum by (le) (rate(hypereyes_run_tool_invocations_bucket[5m])))
      - record: hypereyes:run_tool_invocations:p95_5m
        expr: histogram_quantile(0.95, sum by (le) (rate(hypereyes_run_tool_invocations_bucket[5m])))

      - record: hypereyes:run_prompt_tokens:avg5m
        expr: >
          sum(rate(hypereyes_run_prompt_tokens_sum[5m]))
          / sum(rate(hypereyes_run_prompt_tokens_count[5m]))
      - record: hypereyes:run_completion_tokens:avg5m
        expr: >
          sum(rate(hypereyes_run_completion_tokens_sum[5m]))
          / sum(rate(hypereyes_run_completion_tokens_count[5m]))

      # Runs that ended failed or timed out, over all finished runs.
      - record: hypereyes:run_errors:ratio_rate5m
        expr: >
          (
            sum(rate(hypereyes_runs_total{status=~"failed|timeout"}[5m]))
            or sum(rate(hypereyes_runs_total[5m])) * 0
          )
          / sum(rate(hypereyes_runs_total[5m]))

      - alert: RunsFailing
        expr: hypereyes:run_errors:ratio_rate5m > 0.1
        for: 10m
        labels:
          severity: warning
          service: orchestrator
        annotations:
          summary: "{{ $value | humanizePercentage }} of runs end failed or timed out"
          description: >-
            Over the last 5 minutes {{ $value | humanizePercentage }} of finished runs ended
            with status failed or timeout (threshold 10%, for 10m). The run's error says why:
            look at the orchestrator's log and at hypereyes_runs_total by status; timeouts
            usually follow slow policy calls (hypereyes_turn_policy_duration_seconds) or a
            saturated search adapter, failures a policy that is down (PolicyUnavailable) or
            input images gone from the image store.

  - name: hypereyes-orchestrator
    rules:
      - alert: NoOrchestratorWorker
        expr: absent(up{job="orchestrator"} == 1 and on(job, instance) hypereyes_runs_active)
        for: 2m
        labels:
          severity: critical
          service: orchestrator
        annotations:
          summary: "No orchestrator worker is up"
          description: >-
            For 2 minutes no orchestrator worker has answered its scrape with its run metrics
            (up{job="orchestrator"} is 0 or missing, or hypereyes_runs_active is absent).
            Runs are still accepted by the gateway and queue up in Redis, but nothing executes
            them. Look at the worker containers (docker compose ps orchestrator, docker compose
            logs orchestrator), their /readyz (can they reach Redis?) and the targets page of
            this Prometheus for job orchestrator.

      - alert: QueueBacklogGrowing
        expr: >
          max(
            hypereyes_run_queue_backlog > 50
            and deriv(hypereyes_run_queue_backlog[10m]) > 0
          )
        for: 5m
        labels:
          severity: warning
          service: orchestrator
        annotations:
          summary: "{{ $value }} runs wait for a worker, and the backlog keeps growing"
          description: >-
            hypereyes_run_queue_backlog (runs submitted and not yet delivered to any worker) is
            {{ $value }}, above 50, and has grown over the last 10 minutes: the workers are
            all busy (ORCH_CONCURRENCY runs each) and don't keep up with submissions. Add
            workers, or look for runs that take longer than usual
            (hypereyes:run_duration_seconds:p95_5m, slow policy or search), and at the
            gateway's submission rate (hypereyes_gateway_runs_submitted_total).

  - name: hypereyes-search
    rules:
      - record: hypereyes:search_cache_hit:ratio_rate5m
        expr: >
          (
            sum(rate(hypereyes_search_cache_hits_total[5m]))
            or sum(rate(hypereyes_search_cache_misses_total[5m])) * 0
          )
          / (
            (
              sum(rate(hypereyes_search_cache_hits_total[5m]))
              or sum(rate(hypereyes_search_cache_misses_total[5m])) * 0
            )
            + sum(rate(hypereyes_search_cache_misses_total[5m]))
          )

      # Upstream requests in flight over all replicas, against the shared cap
      # (SEARCH_MAX_INFLIGHT, exported as hypereyes_search_inflight_limit; 64 by default).
      - record: hypereyes:search_inflight_saturation:ratio
        expr: >
          sum(hypereyes_search_inflight_requests)
          / (max(hypereyes_search_inflight_limit) or vector(64))
      - record: hypereyes:search_inflight_saturation:avg5m
        expr: >
          sum(avg_over_time(hypereyes_search_inflight_requests[5m]))
          / (max(hypereyes_search_inflight_limit) or vector(64))

      # Upstream attempts (each retry counts) that did not end ok, over all attempts, by
      # backend (only the serpapi backend goes upstream).
      - record: hypereyes:search_upstream_errors:ratio_rate5m
        expr: >
          (
            sum by (backend) (rate(hypereyes_search_upstream_duration_seconds_count{outcome!="ok"}[5m]))
            or sum by (backend) (rate(hypereyes_search_upstream_duration_seconds_count[5m])) * 0
          )
          / sum by (backend) (rate(hypereyes_search_upstream_duration_seconds_count[5m]))

      - alert: SearchSaturated
        expr: hypereyes:search_inflight_saturation:ratio >= 1
        for: 5m
        labels:
          severity: warning
          service: search-adapter
        annotations:
          summary: "Search upstream requests have been at the in-flight cap for 5 minutes"
          description: >-
            The search adapters have had as many upstream requests in flight as the shared cap
            allows (SEARCH_MAX_INFLIGHT, hypereyes_search_inflight_limit) for 5 minutes, so new
            searches queue (hypereyes_search_queue_length, hypereyes_search_queue_wait_seconds)
            and time out as overloaded. Look at the upstream's latency
            (hypereyes_search_upstream_duration_seconds), the cache hit ratio
            (hypereyes:search_cache_hit:ratio_rate5m), and whether the upstream plan allows a
            higher cap.

      - alert: SearchUpstreamErrors
        expr: hypereyes:search_upstream_errors:ratio_rate5m > 0.05
        for: 10m
        labels:
          severity: warning
          service: search-adapter
        annotations:
          summary: "{{ $value | humanizePercentage }} of upstream search requests to {{ $labels.backend }} fail"
          description: >-
            For 10 minutes more than 5% of the search adapter's upstream requests to backend
            {{ $labels.backend }} have failed ({{ $value | humanizePercentage }} over the last 5
            minutes). hypereyes_search_upstream_duration_seconds_count by outcome tells
            timeouts, unavailability (5xx, 429) and bad answers apart; check the upstream's
            status page and quota, the adapter's log, and hypereyes_search_breaker_open (the
            circuit breaker fails searches fast while it is open).

  - name: hypereyes-gateway
    rules:
      # 5xx answers over all answers of the API (health checks and /metrics left out).
      - record: hypereyes:gateway_5xx:ratio_rate5m
        expr: >
          (
            sum(rate(hypereyes_gateway_requests_total{route!~"/healthz|/readyz|/metrics",code=~"5.."}[5m]))
            or sum(rate(hypereyes_gateway_requests_total{route!~"/healthz|/readyz|/metrics"}[5m])) * 0
          )
          / sum(rate(hypereyes_gateway_requests_total{route!~"/healthz|/readyz|/metrics"}[5m]))

      - alert: GatewayErrors
        expr: hypereyes:gateway_5xx:ratio_rate5m > 0.05
        for: 5m
        labels:
          severity: critical
          service: gateway
        annotations:
          summary: "{{ $value | humanizePercentage }} of gateway API requests answer 5xx"
          description: >-
            For 5 minutes more than 5% of the gateway's API requests have answered with a 5xx
            status ({{ $value | humanizePercentage }} over the last 5 minutes). See which route
            and code in hypereyes_gateway_requests_total, then the gateway's log: 503s usually
            mean Redis is unreachable (the gateway's /readyz), 504s runs that outlive the
            request's wait, 500s a bug.

  - name: hypereyes-policy
    rules:
      # Policy calls that returned (the orchestrator observes only completed calls).
      - record: hypereyes:policy_calls:rate5m
        expr: sum(rate(hypereyes_turn_policy_duration_seconds_count[5m]))

      - alert: PolicyUnavailable
        expr: >
          absent(up{job="policy"} == 1)
          or (
            sum(rate(hypereyes_runs_total{status="failed"}[5m])) > 0
            unless hypereyes:policy_calls:rate5m > 0
          )
        for: 2m
        labels:
          severity: critical
          service: policy
        annotations:
          summary: "The policy server is unavailable"
          description: >-
            For 2 minutes either no policy server (job policy: policy-sim or vLLM) has answered
            its scrape, or runs have been failing while not one policy call returned. Every run
            needs the policy, so runs fail (hypereyes_runs_total{status="failed"}). Look at the
            policy container (docker compose ps/logs policy-sim or vllm: out of GPU memory, a
            model still loading), at its /health, and at the workers' POLICY_URL and
            POLICY_MODEL.

  - name: hypereyes-security
    rules:
      - alert: RedisFull
        expr: sum(increase(hypereyes_gateway_rejections_total{reason="store_full"}[5m])) > 0
        labels:
          severity: critical
          service: gateway
        annotations:
          summary: "Redis is full: {{ $value | humanize }} requests refused in 5 minutes"
          description: >-
            Redis reached its maxmemory and, as it must for the run store, evicts nothing:
            writes fail and the gateway answers 503 with Retry-After. Raise REDIS_MAXMEMORY
            (and the memory Redis may use), or lower GATEWAY_MAX_KEY_STORED_MB, which bounds
            what each API key stores (docs/operations.md#redis-memory).
      - alert: ServiceTokenRefused
        expr: sum by (job) (increase(hypereyes_service_auth_refused_total[5m])) > 0
        labels:
          severity: warning
          service: security
        annotations:
          summary: "{{ $labels.job }} refused {{ $value | humanize }} calls without a valid service token"
          description: >-
            In the last 5 minutes {{ $labels.job }} refused calls to its internal API for a
            missing or wrong service token (hypereyes_service_auth_refused_total by reason).
            Our own services send it, so either one of them has a different
            HYPEREYES_SERVICE_TOKEN (a rotation half done: see docs/security.md) or something
            else inside the network is calling the search API or the policy. Compare the
            token on every pod, and look at the NetworkPolicies.
