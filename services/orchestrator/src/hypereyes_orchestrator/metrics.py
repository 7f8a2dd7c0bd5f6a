"""Prometheus metrics of runs and turns. Histograms, never a per-run label."""

from prometheus_client import Counter, Gauge, Histogram

from hypereyes.telemetry import LATENCY_BUCKETS_S

COUNT_BUCKETS = (0, 1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20, 30, 50)
TOKEN_BUCKETS = (500, 1000, 2000, 4000, 8000, 16_000, 24_000, 32_000, 48_000, 64_000, 128_000)

RUNS = Counter("hypereyes_runs_total", "Finished runs, by status.", ["status"])
ACTIVE = Gauge("hypereyes_runs_active", "Runs being executed by this process.")
TOOL_ROUNDS = Histogram(
    "hypereyes_run_tool_rounds", "Tool-call rounds per run (t_c).", buckets=COUNT_BUCKETS
)
TOOL_INVOCATIONS = Histogram(
    "hypereyes_run_tool_invocations",
    "Regions plus queries searched per run (t_s).",
    buckets=(0, 1, 2, 4, 8, 12, 16, 24, 32, 48, 64, 96, 128),
)
PROMPT_TOKENS = Histogram(
    "hypereyes_run_prompt_tokens", "Prompt tokens per run, over all turns.", buckets=TOKEN_BUCKETS
)
COMPLETION_TOKENS = Histogram(
    "hypereyes_run_completion_tokens",
    "Completion tokens per run, over all turns.",
    buckets=(50, 100, 200, 400, 800, 1600, 3200, 6400, 12_800),
)
RUN_DURATION = Histogram(
    "hypereyes_run_duration_seconds", "Run duration, end to end.", buckets=LATENCY_BUCKETS_S
)
POLICY_LATENCY = Histogram(
    "hypereyes_turn_policy_duration_seconds", "One policy call.", buckets=LATENCY_BUCKETS_S
)
TOOL_LATENCY = Histogram(
    "hypereyes_turn_tool_duration_seconds",
    "One tool round: crops, the batched search, rendering.",
    buckets=LATENCY_BUCKETS_S,
)
QUEUE_WAIT = Histogram(
    "hypereyes_run_queue_wait_seconds",
    "From submission to a worker's first start of the run.",
    buckets=LATENCY_BUCKETS_S,
)
BACKLOG = Gauge(
    "hypereyes_run_queue_backlog", "Runs submitted and not yet delivered to any worker."
)
PENDING = Gauge(
    "hypereyes_run_queue_pending", "Runs delivered to a worker and not yet finished (all workers)."
)
RECLAIMED = Counter(
    "hypereyes_runs_reclaimed_total",
    "Runs this worker took over from one that stopped renewing them (or failed in its task "
    "for them).",
)
RUNS_ALONE = Counter(
    "hypereyes_runs_alone_total",
    "Runs on their last strike this worker held until it could run them alone (it took "
    "nothing new meanwhile).",
)
REFUNDED = Counter(
    "hypereyes_runs_refunded_total",
    "Runs taken from this worker while it was alive (paused, or too slow to renew): the "
    "take-over's strike undone.",
)
FENCED = Counter(
    "hypereyes_worker_fenced_writes_total",
    "Writes of this worker refused because another worker had taken the run over, by write: "
    "`event`, `checkpoint`, `finish`, `renew`.",
    ["write"],
)
SUBMITS_SETTLED = Counter(
    "hypereyes_runs_submits_settled_total",
    "Runs an interrupted submit left queued with no stream entry, ended (failed) by this worker.",
)
ABANDONED = Counter(
    "hypereyes_runs_abandoned_total",
    "Runs this worker stopped because another worker had taken them over.",
)
CHECKPOINT_BYTES = Histogram(
    "hypereyes_run_checkpoint_bytes",
    "Size of a run's checkpoint.",
    buckets=(1e3, 4e3, 16e3, 64e3, 256e3, 1e6, 4e6),
)
POLICY_IMAGES = Counter(
    "hypereyes_policy_images_total",
    "Images in the requests sent to the policy, by form: `data` (the bytes) or `uuid` "
    "(the key of an image vLLM holds).",
    ["form"],
)
POLICY_REQUEST_BYTES = Histogram(
    "hypereyes_policy_request_bytes",
    "Size of a request's body sent to the policy.",
    buckets=(1e3, 4e3, 16e3, 64e3, 256e3, 1e6, 4e6, 16e6),
)
MEDIA_RESENDS = Counter(
    "hypereyes_policy_media_resends_total",
    "Turns sent again with every image's bytes because the policy refused the turn that "
    "named images by uuid (evicted from its cache, restarted, another replica).",
)
