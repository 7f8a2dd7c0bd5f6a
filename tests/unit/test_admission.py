"""Admission to the queue: the backlog's bound, and no run taken that would time out
waiting; `Retry-After` from the pace runs have been ending at."""

from hypereyes_gateway.gateway import admit
from hypereyes_orchestrator.client import Backlog


def test_a_run_is_taken_while_the_queue_is_short_enough() -> None:
    assert admit(Backlog(waiting=0, running=0), 100, timeout_s=30) is None
    assert admit(Backlog(waiting=10, running=5, drain_per_s=1.0), 100, timeout_s=30) is None
    # No pace to go by (nothing ended lately): only the bound applies.
    assert admit(Backlog(waiting=99, running=0), 100, timeout_s=1) is None


def test_a_full_backlog_says_when_it_will_have_room() -> None:
    refused = admit(Backlog(waiting=109, running=8, drain_per_s=2.0), 100, timeout_s=300)
    assert refused is not None and refused.status == 429 and refused.reason == "backlog"
    assert refused.headers == {"Retry-After": "5"}  # 10 runs over, at 2 a second
    idle = admit(Backlog(waiting=100, running=0), 100, timeout_s=300)
    assert idle is not None and idle.headers == {"Retry-After": "5"}  # no pace: 5 s


def test_a_run_that_would_time_out_in_the_queue_is_refused_now() -> None:
    refused = admit(Backlog(waiting=90, running=8, drain_per_s=1.5), 1000, timeout_s=30)
    assert refused is not None and refused.status == 429 and refused.reason == "deadline"
    assert "about 60 s, past its timeout_s of 30 s" in refused.message
    assert refused.headers == {"Retry-After": "30"}
    # The same queue for a run that may wait longer.
    assert admit(Backlog(waiting=90, running=8, drain_per_s=1.5), 1000, timeout_s=120) is None
