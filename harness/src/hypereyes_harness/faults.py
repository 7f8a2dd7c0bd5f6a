"""The search tier's faults the reliability campaign runs under (`tests/chaos`), which the
cap benchmark reproduces (`tool-adapters/search/bench/cap_under_faults.py`)."""

SEARCH_CAP = 16
"""The adapters' global cap on upstream searches in flight, set low (64 in a deployment)
so that the campaign's load presses on it while adapters die holding its leases."""
SERPAPI_FAULTS = {
    "error_rate": 0.2,
    "fail_statuses": [429, 500, 502, 503],
    "hang_rate": 0.02,
    "hang_ms": 3000,  # past the adapter's SERPAPI_TIMEOUT_S: a timeout, then a retry
    "latency_ms": 200,
    "jitter_ms": 400,
}
"""The fake SerpAPI's failures, as its `/_control/config` takes them."""
