"""Latency profiles of what the load tests cannot run here: the model (policy-sim's
settings) and SerpAPI (the fake's). Where each number comes from is in
loadtests/README.md#profiles; `fast` is all zero, to find the system's own CPU ceiling."""

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Profile:
    name: str
    description: str
    policy: dict[str, str] = field(default_factory=dict)
    """policy-sim's environment (SIM_*)."""
    serpapi: dict[str, Any] = field(default_factory=dict)
    """The fake SerpAPI's config (POST /_control/config)."""
    slo_e2e_p95_ms: int = 60_000
    expected_run_s: int = 30
    """Sizes k6's pool of virtual users: arrival rate × this."""
    ramp_rates: str = "0.25,0.5,1,1.5,2,2.5,3"
    stage_s: int = 90
    drop_after_ms: int = 1000
    """stream.js: when a dropped stream is dropped (within the run: runs are short here)."""


H100 = Profile(
    "h100",
    "HyperEyes-30B-A3B (FP8) on vLLM on one H100; SerpAPI's Google (web) and Google Lens",
    policy={
        "SIM_TTFT_MS": "200",
        "SIM_PREFILL_MS_PER_1K": "40",
        "SIM_ITL_MS": "7",
        "SIM_CONCURRENCY_SLOWDOWN": "0.05",
        "SIM_REASONING_TOKENS": "300",
        "SIM_JITTER": "0.2",
    },
    serpapi={
        "engine_latency": {
            "google": {"latency_ms": 800, "jitter_ms": 1400},
            "google_lens": {"latency_ms": 2000, "jitter_ms": 6000},
            "google_reverse_image": {"latency_ms": 2000, "jitter_ms": 6000},
        },
        "error_rate": 0.01,
        "fail_status": 500,
    },
    slo_e2e_p95_ms=60_000,
    expected_run_s=30,
)

FAST = Profile(
    "fast",
    "no latency anywhere: what the system's own processes hold on this machine",
    slo_e2e_p95_ms=2_000,
    expected_run_s=2,
    ramp_rates="4,8,12,16,20,24",
    stage_s=30,
    drop_after_ms=100,
)

PROFILES = {profile.name: profile for profile in (H100, FAST)}
