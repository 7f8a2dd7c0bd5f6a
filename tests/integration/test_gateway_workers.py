"""The gateway as several processes on one port (GATEWAY_WORKERS): each serves it, a
scrape landing on either reports the gateway's metrics as one, and a worker process that
dies is replaced, its gauges dropped and its counts kept."""

import os
import signal
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from hypereyes_harness.stack import Stack, stack
from hypereyes_harness.supervisor import cpu_seconds, wait_until


@pytest.fixture(scope="module")
def hx(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    samples = tmp_path_factory.mktemp("metrics")
    (samples / "counter_999999.db").write_bytes(b"an earlier start's samples")
    # Every turn 60 s: a stream stays open for as long as the test needs it (and the worker,
    # stopped, does not wait for it).
    with stack(
        sim_env={"SIM_TTFT_MS": "60000"},
        worker_env={"ORCH_DRAIN_TIMEOUT_S": "0"},
        GATEWAY_WORKERS=2,
        PROMETHEUS_MULTIPROC_DIR=str(samples),
    ) as running:
        yield running
    assert not (samples / "counter_999999.db").exists()  # emptied at the start


def processes(hx: Stack) -> list[int]:
    """The gateway's worker processes (not uvicorn's supervisor, nor multiprocessing's
    resource tracker)."""
    supervisor = hx.procs[-1].popen.pid
    children = [
        int(pid)
        for task in Path(f"/proc/{supervisor}/task").glob("*/children")
        for pid in task.read_text().split()
    ]
    return [pid for pid in children if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()]


def scrape(hx: Stack) -> dict[str, float]:
    """Each sample of the gateway's /metrics, by its name and labels."""
    text = httpx.get(f"{hx.gateway}/metrics", headers={"Connection": "close"}).text
    return {
        sample.name + str(sorted(sample.labels.items())): sample.value
        for family in text_string_to_metric_families(text)
        for sample in family.samples
    }


HEALTHZ = "hypereyes_gateway_requests_total[('code', '200'), ('route', '/healthz')]"
STREAMS = "hypereyes_gateway_streams_active[]"


def healthz(hx: Stack, times: int) -> None:
    for _ in range(times):  # each on its own connection, accepted by a process awake
        answer = httpx.get(f"{hx.gateway}/healthz", headers={"Connection": "close"})
        assert answer.status_code == 200


def test_each_process_serves_the_port_and_scrapes_report_them_together(hx: Stack) -> None:
    first, second = processes(hx)
    served = scrape(hx).get(HEALTHZ, 0.0)
    # One process stopped at a time: the other takes every connection. (Briefly: uvicorn's
    # supervisor replaces a worker that does not answer its pings for 5 s.)
    for stopped in (first, second):
        os.kill(stopped, signal.SIGSTOP)
        try:
            healthz(hx, 10)
        finally:
            os.kill(stopped, signal.SIGCONT)
    # The 20 requests counted once, whichever process each scrape lands on.
    for _ in range(6):
        assert scrape(hx)[HEALTHZ] == served + 20
    # The gateway's CPU: both processes', as /proc counts them.
    before = cpu_seconds(first) + cpu_seconds(second)
    reported = scrape(hx)["process_cpu_seconds_total[]"]
    after = cpu_seconds(first) + cpu_seconds(second)
    assert before - 0.01 <= reported <= after + 0.01
    assert processes(hx) == [first, second]  # neither was replaced


# Last: it replaces a process.
def test_a_dead_process_is_replaced_and_its_gauges_dropped(hx: Stack) -> None:
    first, second = processes(hx)
    with httpx.Client(base_url=hx.gateway, headers=hx.headers(), timeout=30) as http:
        os.kill(first, signal.SIGSTOP)  # the stream is the second's
        try:
            body = {"question": "What is Hubble?", "options": {"stream": True}}
            with http.stream("POST", "/v1/ask", json=body) as events:
                assert events.status_code == 200
                lines = events.iter_lines()
                assert "event: run.queued" in lines  # read up to it
                healthz(hx, 3)  # the second's too
                os.kill(first, signal.SIGCONT)
                assert scrape(hx)[STREAMS] == 1
                counted = scrape(hx)[HEALTHZ]
                os.kill(second, signal.SIGKILL)
                with pytest.raises(httpx.RemoteProtocolError):
                    list(lines)  # the stream's connection went with its process
        finally:
            os.kill(first, signal.SIGCONT)
    wait_until(
        lambda: len(processes(hx)) == 2 and second not in processes(hx),
        timeout_s=30,
        what="uvicorn to replace the killed gateway process",
    )
    after = scrape(hx)
    assert after[STREAMS] == 0  # the dead process's stream no longer counts
    assert after[HEALTHZ] == counted  # its requests still do
