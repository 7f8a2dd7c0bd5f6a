"""What the store's operations answer: typed, never Redis's raw replies."""

from dataclasses import dataclass
from typing import Literal, NamedTuple

from pydantic import BaseModel

from hypereyes_api.events import RunEvent
from hypereyes_api.runs import RunRequest
from hypereyes_orchestrator.state import RunState


class RunNotFound(LookupError):
    """No such run (never submitted, or expired)."""


class Backlog(BaseModel):
    waiting: int
    """Submitted, not yet delivered to a worker."""
    running: int
    """Delivered to a worker, not finished."""
    drain_per_s: float = 0.0
    """Runs ended per second (all workers) over the last minute, or since runs began to end
    within it (at least 10 s): how fast the queue moves."""

    def wait_s(self) -> float | None:
        """How long a run queued now would wait for a worker, at the recent pace; None
        with no pace to go by (nothing ended in the last minute)."""
        return self.waiting / self.drain_per_s if self.drain_per_s > 0 else None


Claim = Literal["held", "cancel", "lost"]
"""A worker's hold on a run: still its own, its own with a cancellation asked, or taken
over by another worker (stop at once)."""
Cancelled = Literal["missing", "cancelled", "requested", "finished"]
"""A cancellation: no such run, ended while queued, flagged for its worker, or the run had
already finished."""
Release = Literal["shutdown", "failed", "cut_off"]
"""Why a worker hands a run back: it is shutting down (not an attempt), its task for the
run failed (a strike), or Redis failed under it (an attempt, no strike)."""


@dataclass(frozen=True)
class Delivery:
    """A stream entry given to a worker: a run to start, or resume."""

    entry: str
    run_id: str | None
    """None for an entry that names no valid run (to be dropped)."""
    trace: dict[str, str]


@dataclass(frozen=True)
class Started:
    """The run is this worker's now."""

    attempts: int
    now_ms: int
    created_ms: int
    first_started_ms: int
    """When a worker first started it: its time queued ended then, whatever came after."""
    cancel_requested: bool
    request_json: bytes
    checkpoint_json: bytes | None
    strikes: int = 0
    """Take-overs since the run last finished a turn (this one included): its workers
    stopped, or failed in their task for it, with no progress in between."""
    taken_over: bool = False
    """This start took the run over from a worker that stopped renewing it."""

    def read(self) -> tuple[RunRequest, RunState]:
        """The request and the state to go on from (a fresh one before the first
        checkpoint). Raises ValidationError for one that can't be read."""
        request = RunRequest.model_validate_json(self.request_json)
        if self.checkpoint_json:
            return request, RunState.model_validate_json(self.checkpoint_json)
        return request, RunState(
            question=request.question, images=request.images, options=request.options
        )


@dataclass(frozen=True)
class EventBatch:
    events: list[RunEvent]
    last: str
    """The id to read on from (past entries that were not ours, too)."""
    ended: bool
    """`run.finished` was among them: nothing follows."""
    more: bool = False
    """The read stopped at its count: the stream may hold more past `last`."""


class Ended(NamedTuple):
    finished: frozenset[str]
    """Runs that ended (their record says so)."""
    missing: frozenset[str]
    """Runs with no record: expired, or not stored yet."""
