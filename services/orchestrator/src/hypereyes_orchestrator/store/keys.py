"""The run store's layout in Redis: its keys (see the package's docstring) and limits."""

import re

STREAM = "hx:{runs}"
GROUP = "workers"
WORKERS = "hx:{runs}:workers"
EVENTS_MAXLEN = 10_000
EVENTS_PER_READ = 100
RUN_TTL_S = 86_400
"""How long a run, its events and its images are kept by default (`ORCH_RUN_TTL_S`)."""
RUN_ID = re.compile(r"^[A-Za-z0-9_.:-]{1,100}$")


def run_key(run_id: str) -> str:
    return f"hx:run:{{{run_id}}}"


def run_id_of(key: str) -> str | None:
    """The run whose record `key` is (`run_key`'s inverse); None for any other key."""
    match = _RUN_KEY.fullmatch(key)
    return match[1] if match else None


_RUN_KEY = re.compile(r"hx:run:\{(.+)\}")


def events_key(run_id: str) -> str:
    return f"hx:run:{{{run_id}}}:events"


LIVE = ":live"


def live_channel(run_id: str) -> str:
    """Where the run's events are published as they are appended (`run_key` + `LIVE`)."""
    return f"{run_key(run_id)}{LIVE}"


SUBMITTING = "hx:{runs}:submitting"
"""Runs being submitted (id → when, ms by the submitter's clock), until their entry is
queued. A submit interrupted in between (its submitter killed, Redis lost) leaves a run
queued that no entry will ever start, and its id here: a worker ends that run."""
SUBMIT_LEFT_AFTER_MS = 30_000
"""A submit this old that has not queued its entry was interrupted."""
SUBMIT_INTERRUPTED = (
    "its submission was interrupted before it was queued (the submitter was answered with "
    "an error, or never answered); it never ran"
)
FINISHED = "hx:{runs}:finished:"
"""Runs ended, counted per 10-second bucket (`{FINISHED}{ms // BUCKET_MS}`): the queue's
drain rate, for admission."""
BUCKET_MS = 10_000
DRAIN_WINDOW_MS = 60_000
