"""Fixtures shared by every tier: a real Redis server for the session, real processes;
and the `procs` mark, which `make check` leaves out.

In-process services (ASGI apps in the test's event loop) and the engine factory are in
`tests/integration/conftest.py`."""

import subprocess
from collections.abc import AsyncIterator, Callable, Generator, Iterator
from typing import Any

import httpx
import pytest
import redis
from redis.asyncio import Redis

from hypereyes_harness.procs import (
    Processes,
    start_fake_serpapi,
    start_policy_sim,
    start_search_adapter,
)
from hypereyes_harness.supervisor import Process, redis_server

FAKE_SERPAPI_KEY = "test-key"
PROCESS_FIXTURES = frozenset(
    {
        # here
        "redis_url",
        "processes",
        "adapter",
        "heuristic_sim",
        "fake_serpapi_session",
        # a module's own stack, by convention
        "hx",
        "slow_hx",
        # test_cluster, test_deployment_security, test_eval, test_fetch, test_loadtests
        "nodes",
        "acl_redis",
        "local",
        "judge",
        "upstream",
        "cert",
        "loaded",
    }
)
"""The fixtures that start processes (a Redis, our services, the fakes, openssl). A test
that uses one, itself or through another fixture, is marked `procs`; one that starts a
process in its body says so with `pytest.mark.procs`. `make check` fails a test that
starts one unmarked, and says so."""


@pytest.hookimpl(tryfirst=True)  # before `-m` deselects by marks
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if PROCESS_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.procs)


_LEFT_OUT: list[pytest.Item] = []


def pytest_deselected(items: list[pytest.Item]) -> None:
    _LEFT_OUT.extend(items)


def _quick(config: pytest.Config) -> bool:
    """Whether this is the quick tier: `-m "not procs"`, as `make check` runs."""
    return "not procs" in (config.option.markexpr or "")


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    """In `make check`, one line: what it left out, for `make test`."""
    if not _quick(config):
        return
    procs = sum(1 for item in _LEFT_OUT if item.get_closest_marker("procs"))
    terminalreporter.write_line(
        f"make check left out {procs} tests that start processes and "
        f"{len(_LEFT_OUT) - procs} of the slow, vLLM, GuideLLM and container tiers: "
        "make test runs the first, make test-slow and the rest the others"
    )


def pytest_configure(config: pytest.Config) -> None:
    """With `-m "not procs"` (`make check`), a test that starts a process anyway fails
    and says how to mark it, rather than quietly making the quick tier slow."""
    if not _quick(config):
        return

    def refuse(self: subprocess.Popen[Any], args: Any, *rest: Any, **kwargs: Any) -> None:
        raise RuntimeError(
            f"`make check` starts no process, and this test started {args!r}: mark it "
            "`pytest.mark.procs`, or take the process from a fixture in PROCESS_FIXTURES"
        )

    setattr(subprocess.Popen, "_execute_child", refuse)  # noqa: B010 (a private method)


@pytest.fixture(scope="session")
def redis_url() -> Iterator[str]:
    with redis_server() as url:
        yield url


@pytest.fixture
def redis_sync(redis_url: str) -> Iterator[redis.Redis]:
    """A client of a Redis emptied for this test."""
    client = redis.Redis.from_url(redis_url)
    client.flushall()
    yield client
    client.close()


@pytest.fixture
async def redis_async(redis_sync: redis.Redis, redis_url: str) -> AsyncIterator[Redis]:
    """An asyncio client of a Redis emptied for this test."""
    connection = Redis.from_url(redis_url)
    yield connection
    await connection.aclose()


@pytest.fixture(scope="session")
def adapter(redis_url: str) -> Iterator[str]:
    """A search-adapter process on the demo corpus (the local backend), for the session."""
    proc, url = start_search_adapter({"REDIS_URL": redis_url})
    yield url
    proc.stop()


@pytest.fixture(scope="session")
def heuristic_sim() -> Iterator[str]:
    """A policy-sim process with its heuristic policy, for the session: its POLICY_URL."""
    proc, url = start_policy_sim({})
    yield f"{url}/v1"
    proc.stop()


@pytest.fixture(scope="session")
def fake_serpapi_session() -> Iterator[str]:
    proc, url = start_fake_serpapi()
    yield url
    proc.stop()


@pytest.fixture
def fake_serpapi(fake_serpapi_session: str) -> str:
    """The fake SerpAPI server, its counters and failure injection reset for this test."""
    httpx.post(f"{fake_serpapi_session}/_control/reset").raise_for_status()
    return fake_serpapi_session


AdapterFactory = Callable[..., tuple[Process, str]]


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    """Keep each phase's report on its test, so that fixtures can tell a failed test."""
    report = yield
    setattr(item, f"report_{report.when}", report)
    return report


@pytest.fixture
def processes(request: pytest.FixtureRequest) -> Iterator[Processes]:
    """Processes this test starts (`processes.keep(start_…(env))`), stopped after it; a
    failed test prints the end of each one's log (what CI shows of a rare failure)."""
    procs = Processes()
    yield procs
    procs.stop_all()
    report = getattr(request.node, "report_call", None)
    if report is not None and report.failed:
        procs.print_logs()


@pytest.fixture
def start_adapter(redis_sync: redis.Redis, redis_url: str, processes: Processes) -> AdapterFactory:
    """Start search-adapter processes (`start_adapter(**env)`); all stopped after the test."""

    def start(**env: str | int | float) -> tuple[Process, str]:
        return processes.keep(
            start_search_adapter({"REDIS_URL": redis_url, **{k: str(v) for k, v in env.items()}})
        )

    return start


@pytest.fixture
def serpapi_env(fake_serpapi: str) -> dict[str, str]:
    """Settings of an adapter on the serpapi backend, pointed at the fake server."""
    return {
        "SEARCH_BACKEND": "serpapi",
        "SERPAPI_API_KEY": FAKE_SERPAPI_KEY,
        "SERPAPI_BASE_URL": fake_serpapi,
        "SERPAPI_BACKOFF_S": "0.01",
        "SEARCH_URL_SIGNING_KEY": "test-signing-key",
    }
