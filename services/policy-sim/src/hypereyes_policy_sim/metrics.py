"""Prometheus metrics under vLLM's own names, for what the simulator simulates.

Dashboards and alerts written for vLLM work unchanged against it.
"""

from prometheus_client import Counter, Gauge, Histogram

from hypereyes.telemetry import LATENCY_BUCKETS_S

RUNNING = Gauge("vllm:num_requests_running", "Requests being answered.", ["model_name"])
WAITING = Gauge("vllm:num_requests_waiting", "Requests queued (always 0 here).", ["model_name"])
PROMPT_TOKENS = Counter("vllm:prompt_tokens", "Prompt tokens (approximate).", ["model_name"])
GENERATION_TOKENS = Counter(
    "vllm:generation_tokens", "Generated tokens (approximate).", ["model_name"]
)
SUCCESS = Counter(
    "vllm:request_success",
    "Finished requests, by finish reason.",
    ["model_name", "finished_reason"],
)
TTFT = Histogram(
    "vllm:time_to_first_token_seconds",
    "Time to first token.",
    ["model_name"],
    buckets=LATENCY_BUCKETS_S,
)
ITL = Histogram(
    "vllm:inter_token_latency_seconds",
    "Time between output tokens.",
    ["model_name"],
    buckets=LATENCY_BUCKETS_S,
)
E2E = Histogram(
    "vllm:e2e_request_latency_seconds",
    "Request latency, end to end.",
    ["model_name"],
    buckets=LATENCY_BUCKETS_S,
)
MM_CACHE_QUERIES = Counter(
    "vllm:mm_cache_queries", "Images looked up in the multimodal cache.", ["model_name"]
)
MM_CACHE_HITS = Counter(
    "vllm:mm_cache_hits", "Images found in the multimodal cache.", ["model_name"]
)
INJECTED_FAULTS = Counter(
    "hypereyes_policy_sim_injected_faults_total", "Faults injected on purpose, by kind.", ["kind"]
)
