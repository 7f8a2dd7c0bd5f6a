"""Prometheus metrics of the gateway. Labels are bounded: route templates, not paths."""

from prometheus_client import Counter, Gauge, Histogram

from hypereyes.telemetry import LATENCY_BUCKETS_S

REQUESTS = Counter(
    "hypereyes_gateway_requests_total", "Requests, by route and status code.", ["route", "code"]
)
DURATION = Histogram(
    "hypereyes_gateway_request_duration_seconds",
    "Time to the response's first byte (a stream's start, not its end), by route.",
    ["route"],
    buckets=LATENCY_BUCKETS_S,
)
REJECTED = Counter(
    "hypereyes_gateway_rejections_total",
    "Requests refused before a run was queued, by reason.",
    ["reason"],
)
RUNS = Counter("hypereyes_gateway_runs_submitted_total", "Runs queued, by entry point.", ["api"])
LOST = Counter(
    "hypereyes_gateway_runs_lost_total",
    "Runs a client waited on whose record vanished from the store (Redis lost its last "
    "writes, or the run expired): the client was told to ask again.",
)
STREAMS = Gauge(
    "hypereyes_gateway_streams_active",
    "Server-Sent Event streams open.",
    multiprocess_mode="livesum",  # the gateway's, however many processes it runs as
)
FETCH = Histogram(
    "hypereyes_gateway_image_fetch_seconds",
    "Fetching one image URL, redirects included.",
    buckets=LATENCY_BUCKETS_S,
)
RUN_IMAGE = Histogram(
    "hypereyes_gateway_run_image_seconds",
    "Serving one of a run's images (`/v1/runs/{id}/images/…`): an input read as stored, or "
    "a crop cut again from it.",
    ["kind"],
    buckets=LATENCY_BUCKETS_S,
)
