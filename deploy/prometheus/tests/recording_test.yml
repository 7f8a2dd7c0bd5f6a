# Unit tests of the recording rules: promtool test rules deploy/prometheus/tests/*.yml
#
# Counters rise by a fixed amount each minute, so rate() is the same whether or not the
# window holds its first sample (Prometheus 2 vs 3), and the amounts are chosen so that the
# expected values are exact in floating point: promtool compares them exactly, and sums of
# three or more series run in no fixed order, so their rates are whole or binary fractions.
rule_files:
  - ../rules/hypereyes.yml

evaluation_interval: 1m

tests:
  - name: runs — means, quantiles, tokens and the error ratio per run
    interval: 1m
    input_series:
      # 60 runs a minute: 54 completed, 6 failed, none timed out (no such series yet).
      - series: 'hypereyes_runs_total{job="orchestrator",instance="orchestrator:8091",status="completed"}'
        values: '0+54x10'
      - series: 'hypereyes_runs_total{job="orchestrator",instance="orchestrator:8091",status="failed"}'
        values: '0+6x10'
      # Every run: 2 tool rounds, 4 invocations, 4,500 prompt and 200 completion tokens, 3 s.
      - series: 'hypereyes_run_tool_rounds_sum{job="orchestrator",instance="orchestrator:8091"}'
        values: '0+120x10'
      - series: 'hypereyes_run_tool_rounds_count{job="orchestrator",instance="orchestrator:8091"}'
        values: '0+60x10'
      - series: 'hypereyes_run_tool_rounds_bucket{job="orchestrator",instance="orchestrator:8091",le="1"}'
        values: '0x10'
      - series: 'hypereyes_run_tool_rounds_bucket{job="orchestrator",instance="orchestrator:8091",le="2"}'
        values: '0+60x10'
      - series: 'hypereyes_run_tool_rounds_bucket{job="orchestrator",instance="orchestrator:8091",le="+Inf"}'
        values: '0+60x10'
      - series: 'hypereyes_run_tool_invocations_sum{job="orchestrator",instance="orchestrator:8091"}'
        values: '0+240x10'
      - series: 'hypereyes_run_tool_invocations_count{job="orchestrator",instance="orchestrator:8091"}'
        values: '0+60x10'
      - series: 'hypereyes_run_tool_invocations_bucket{job="orchestrator",instance="orchestrator:8091",le="2"}'
        values: '0x10'
      - series: 'hypereyes_run_tool_invocations_bucket{job="orchestrator",instance="orchestrator:8091",le="4"}'
        values: '0+60x10'
      - series: 'hypereyes_run_tool_invocations_bucket{job="orchestrator",instance="orchestrator:8091",le="+Inf"}'
        values: '0+60x10'
      - series: 'hypereyes_run_prompt_tokens_sum{job="orchestrator",instance="orchestrator:8091"}'
        values: '0+270000x10'
      - series: 'hypereyes_run_prompt_tokens_count{job="orchestrator",instance="orchestrator:8091"}'
        values: '0+60x10'
      - series: 'hypereyes_run_completion_tokens_sum{job="orchestrator",instance="orchestrator:8091"}'
        values: '0+12000x10'
      - series: 'hypereyes_run_completion_tokens_count{job="orchestrator",instance="orchestrator:8091"}'
        values: '0+60x10'
      - series: 'hypereyes_run_duration_seconds_sum{job="orchestrator",instance="orchestrator:8091"}'
        values: '0+180x10'
      - series: 'hypereyes_run_duration_seconds_count{job="orchestrator",instance="orchestrator:8091"}'
        values: '0+60x10'
      - series: 'hypereyes_run_duration_seconds_bucket{job="orchestrator",instance="orchestrator:8091",le="2.5"}'
        values: '0x10'
      - series: 'hypereyes_run_duration_seconds_bucket{job="orchestrator",instance="orchestrator:8091",le="5"}'
        values: '0+60x10'
      - series: 'hypereyes_run_duration_seconds_bucket{job="orchestrator",instance="orchestrator:8091",le="+Inf"}'
        values: '0+60x10'
      - series: 'hypereyes_turn_policy_duration_seconds_count{job="orchestrator",instance="orchestrator:8091"}'
        values: '0+180x10'
    promql_expr_test:
      - expr: hypereyes:runs_finished:rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:runs_finished:rate5m'
            value: 1
      - expr: hypereyes:run_errors:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:run_errors:ratio_rate5m'
            value: 0.1
      - expr: hypereyes:run_tool_rounds:avg5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:run_tool_rounds:avg5m'
            value: 2
      # Quantiles interpolate within the (1, 2] bucket.
      - expr: hypereyes:run_tool_rounds:p50_5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:run_tool_rounds:p50_5m'
            value: 1.5
      - expr: hypereyes:run_tool_rounds:p95_5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:run_tool_rounds:p95_5m'
            value: 1.95
      - expr: hypereyes:run_tool_invocations:avg5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:run_tool_invocations:avg5m'
            value: 4
      - expr: hypereyes:run_tool_invocations:p50_5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:run_tool_invocations:p50_5m'
            value: 3
      - expr: hypereyes:run_tool_invocations:p95_5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:run_tool_invocations:p95_5m'
            value: 3.9
      - expr: hypereyes:run_prompt_tokens:avg5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:run_prompt_tokens:avg5m'
            value: 4500
      - expr: hypereyes:run_completion_tokens:avg5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:run_completion_tokens:avg5m'
            value: 200
      - expr: hypereyes:run_duration_seconds:avg5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:run_duration_seconds:avg5m'
            value: 3
      - expr: hypereyes:run_duration_seconds:p50_5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:run_duration_seconds:p50_5m'
            value: 3.75
      - expr: hypereyes:run_duration_seconds:p95_5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:run_duration_seconds:p95_5m'
            value: 4.875
      - expr: hypereyes:policy_calls:rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:policy_calls:rate5m'
            value: 3

  - name: runs — the error ratio reads 0 before any run failed, and counts timeouts
    interval: 1m
    input_series:
      - series: 'hypereyes_runs_total{job="orchestrator",instance="a",status="completed"}'
        values: '0+60x10'
      - series: 'hypereyes_runs_total{job="orchestrator",instance="b",status="completed"}'
        values: '0+30x10'
      - series: 'hypereyes_runs_total{job="orchestrator",instance="b",status="timeout"}'
        values: '_x4 0+15x6'
      - series: 'hypereyes_runs_total{job="orchestrator",instance="b",status="failed"}'
        values: '_x4 0+15x6'
    promql_expr_test:
      - expr: hypereyes:run_errors:ratio_rate5m
        eval_time: 4m
        exp_samples:
          - labels: 'hypereyes:run_errors:ratio_rate5m'
            value: 0
      # 90 completed and 30 failed or timed out a minute, over two workers.
      - expr: hypereyes:run_errors:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:run_errors:ratio_rate5m'
            value: 0.25

  - name: search — cache hit ratio, in-flight saturation over replicas, upstream errors
    interval: 1m
    input_series:
      - series: 'hypereyes_search_cache_hits_total{job="search-adapter",instance="a",kind="text"}'
        values: '0+120x10'
      - series: 'hypereyes_search_cache_hits_total{job="search-adapter",instance="a",kind="image"}'
        values: '0+60x10'
      - series: 'hypereyes_search_cache_misses_total{job="search-adapter",instance="a",kind="text"}'
        values: '0+30x10'
      - series: 'hypereyes_search_cache_misses_total{job="search-adapter",instance="a",kind="image"}'
        values: '0+30x10'
      # Two replicas under the shared cap of 64.
      - series: 'hypereyes_search_inflight_requests{job="search-adapter",instance="a"}'
        values: '32x10'
      - series: 'hypereyes_search_inflight_requests{job="search-adapter",instance="b"}'
        values: '16x5 0 20x4'
      - series: 'hypereyes_search_inflight_limit{job="search-adapter",instance="a"}'
        values: '64x10'
      - series: 'hypereyes_search_inflight_limit{job="search-adapter",instance="b"}'
        values: '64x10'
      # serpapi: 19 ok and 1 failed attempt a second; local has no errors series yet.
      - series: 'hypereyes_search_upstream_duration_seconds_count{job="search-adapter",instance="a",backend="serpapi",kind="text",outcome="ok"}'
        values: '0+900x10'
      - series: 'hypereyes_search_upstream_duration_seconds_count{job="search-adapter",instance="a",backend="serpapi",kind="image",outcome="ok"}'
        values: '0+240x10'
      - series: 'hypereyes_search_upstream_duration_seconds_count{job="search-adapter",instance="a",backend="serpapi",kind="text",outcome="upstream_timeout"}'
        values: '0+60x10'
      - series: 'hypereyes_search_upstream_duration_seconds_count{job="search-adapter",instance="b",backend="other",kind="text",outcome="ok"}'
        values: '0+10x10'
    promql_expr_test:
      - expr: hypereyes:search_cache_hit:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:search_cache_hit:ratio_rate5m'
            value: 0.75
      - expr: hypereyes:search_inflight_saturation:ratio
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:search_inflight_saturation:ratio'
            value: 0.8125
      # b averages 16 over the window whether or not it holds the sample at its start (5m):
      # Prometheus 2 includes it, Prometheus 3 does not.
      - expr: hypereyes:search_inflight_saturation:avg5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:search_inflight_saturation:avg5m'
            value: 0.75
      - expr: hypereyes:search_upstream_errors:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:search_upstream_errors:ratio_rate5m{backend="serpapi"}'
            value: 0.05
          - labels: 'hypereyes:search_upstream_errors:ratio_rate5m{backend="other"}'
            value: 0

  - name: search — no hits yet reads 0; no exported limit falls back to the cap of 64
    interval: 1m
    input_series:
      - series: 'hypereyes_search_cache_misses_total{job="search-adapter",instance="a",kind="text"}'
        values: '0+10x10'
      - series: 'hypereyes_search_inflight_requests{job="search-adapter",instance="a"}'
        values: '16x10'
    promql_expr_test:
      - expr: hypereyes:search_cache_hit:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:search_cache_hit:ratio_rate5m'
            value: 0
      - expr: hypereyes:search_inflight_saturation:ratio
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:search_inflight_saturation:ratio'
            value: 0.25

  - name: gateway — 5xx ratio of the API, health checks and /metrics left out
    interval: 1m
    input_series:
      - series: 'hypereyes_gateway_requests_total{job="gateway",instance="gateway:8080",route="/v1/ask",code="200"}'
        values: '0+4800x10'
      - series: 'hypereyes_gateway_requests_total{job="gateway",instance="gateway:8080",route="/v1/ask",code="504"}'
        values: '0+300x10'
      - series: 'hypereyes_gateway_requests_total{job="gateway",instance="gateway:8080",route="/v1/runs/{run_id}",code="500"}'
        values: '0+300x10'
      - series: 'hypereyes_gateway_requests_total{job="gateway",instance="gateway:8080",route="/v1/runs/{run_id}",code="404"}'
        values: '0+600x10'
      - series: 'hypereyes_gateway_requests_total{job="gateway",instance="gateway:8080",route="/readyz",code="503"}'
        values: '0+500x10'
      - series: 'hypereyes_gateway_requests_total{job="gateway",instance="gateway:8080",route="/healthz",code="200"}'
        values: '0+500x10'
      - series: 'hypereyes_gateway_requests_total{job="gateway",instance="gateway:8080",route="/metrics",code="200"}'
        values: '0+4x10'
    promql_expr_test:
      - expr: hypereyes:gateway_5xx:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:gateway_5xx:ratio_rate5m'
            value: 0.1

  - name: gateway — the 5xx ratio reads 0 when nothing failed
    interval: 1m
    input_series:
      - series: 'hypereyes_gateway_requests_total{job="gateway",instance="gateway:8080",route="/v1/ask",code="200"}'
        values: '0+80x10'
    promql_expr_test:
      - expr: hypereyes:gateway_5xx:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'hypereyes:gateway_5xx:ratio_rate5m'
            value: 0
