"""Prometheus metrics of the search adapter. Labels are bounded: backend, kind, outcome."""

from prometheus_client import Counter, Gauge, Histogram

from hypereyes.telemetry import LATENCY_BUCKETS_S

REQUESTS = Counter(
    "hypereyes_search_requests_total",
    "Search entries answered, by backend, kind (text/image) and outcome (ok or error type).",
    ["backend", "kind", "outcome"],
)
BATCHES = Counter(
    "hypereyes_search_batches_total",
    "Batches received on POST /v1/search, by HTTP status.",
    ["status"],
)
BATCH_ENTRIES = Histogram(
    "hypereyes_search_batch_entries", "Entries per batch.", buckets=(1, 2, 4, 8, 16, 32, 64)
)
CACHE_HITS = Counter("hypereyes_search_cache_hits_total", "Cache hits, by kind.", ["kind"])
CACHE_MISSES = Counter("hypereyes_search_cache_misses_total", "Cache misses, by kind.", ["kind"])
EVAL_CACHE_ENTRIES = Counter(
    "hypereyes_search_eval_cache_entries_total",
    "Entries searched in an evaluation's own cache (`cache` of the request), by mode.",
    ["mode"],
)
SINGLEFLIGHT_SHARED = Counter(
    "hypereyes_search_singleflight_shared_total",
    "Misses answered by another caller's identical upstream call instead of their own.",
    ["kind"],
)
UPSTREAM_LATENCY = Histogram(
    "hypereyes_search_upstream_duration_seconds",
    "Latency of one upstream request (one attempt), by backend, kind and outcome.",
    ["backend", "kind", "outcome"],
    buckets=LATENCY_BUCKETS_S,
)
UPSTREAM_RETRIES = Counter(
    "hypereyes_search_upstream_retries_total", "Upstream attempts retried.", ["backend", "kind"]
)
INFLIGHT = Gauge(
    "hypereyes_search_inflight_requests",
    "Upstream requests this replica has in flight (sum over replicas ≤ SEARCH_MAX_INFLIGHT).",
)
INFLIGHT_LIMIT = Gauge(
    "hypereyes_search_inflight_limit", "SEARCH_MAX_INFLIGHT, the cap shared by all replicas."
)
LEASES_PUT_BACK = Counter(
    "hypereyes_search_leases_put_back_total",
    "In-flight leases held by this replica that Redis had lost (a restart that lost its last "
    "writes, or a stall past the TTL), counted again.",
)
QUEUE_LENGTH = Gauge(
    "hypereyes_search_queue_length", "Entries of this replica waiting for an in-flight slot."
)
QUEUE_WAIT = Histogram(
    "hypereyes_search_queue_wait_seconds",
    "Time an upstream request waited for an in-flight slot.",
    buckets=LATENCY_BUCKETS_S,
)
BREAKER_OPEN = Gauge(
    "hypereyes_search_breaker_open", "1 while the backend's circuit breaker is open.", ["backend"]
)
PUBLIC_REQUESTS = Counter(
    "hypereyes_search_public_requests_total",
    "Requests to the public listener, by outcome: served (a signed image), invalid (a "
    "forged, tampered or expired link), expired (the image left Redis), unavailable (Redis "
    "down), not_found (any other path or method).",
    ["outcome"],
)
