"""How one process follows many runs: delivery delay against the number of followers.

    PYTHONPATH=. .venv/bin/python services/orchestrator/bench/bench_follow.py [1000 5000 10000]

For each count, that many followers (each its own run, as waiting clients are) follow
through one `EventHub` in this process, over a pool of 16 connections to a private Redis;
another process writes each run's events as the worker does (a turn every 0.5 s, as a
fast policy would; the runs' turns spread over that half second, not in step).
An entry's id is the Redis server's clock when it was written (the same machine's clock
here). Printed: delay from the write to the follower's read (p50, p99), this
process's CPU per delivered event, its memory per follower, and its Redis connections.
"""

import asyncio
import gc
import multiprocessing
import os
import resource
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

from redis.asyncio import BlockingConnectionPool, Redis

from hypereyes_api import events
from hypereyes_api.runs import RunResult
from hypereyes_harness.supervisor import redis_server
from hypereyes_orchestrator.follow import EventHub
from hypereyes_orchestrator.store import EMIT, RunStore, events_key, run_key

TURNS = 4
TURN_S = 0.5
WORKER = "bench-worker"


def _writer(url: str, runs: int) -> None:
    """Another process: every run's events, a turn each TURN_S, as the worker writes them
    (its EMIT script: appended to the stream, published on the channel), pipelined."""

    async def write() -> None:
        redis = Redis.from_url(url)
        emit = redis.register_script(EMIT)

        async def each(event: events.Event, runs: range) -> None:
            async with redis.pipeline(transaction=False) as pipe:
                for n in runs:
                    keys = [run_key(f"run_{n}"), events_key(f"run_{n}")]
                    args: list[Any] = [WORKER, event.type, event.model_dump_json(), 3600, 10_000]
                    await emit(keys=keys, args=args, client=pipe)
                await pipe.execute()

        # Runs don't turn in step: each turn's writes are spread over its TURN_S.
        slices = 50  # a write every 10 ms
        for turn in range(TURNS):
            for part in range(slices):
                began = time.monotonic()
                await each(events.TurnStarted(turn=turn), range(part, runs, slices))
                await asyncio.sleep(max(0.0, TURN_S / slices - (time.monotonic() - began)))
        finished = events.RunFinished.model_validate(
            RunResult.empty("cancelled", "the benchmark's end"), from_attributes=True
        )
        await each(finished, range(runs))
        await redis.aclose()

    asyncio.run(write())


async def _measure(url: str, followers: int) -> dict[str, float]:
    pool = BlockingConnectionPool.from_url(url, max_connections=16, timeout=30)
    redis = Redis(connection_pool=pool)
    await redis.flushall()
    store = RunStore(redis)
    for n in range(followers):
        mapping = {"status": "running", "request": "{}", "owner": WORKER}
        await redis.hset(run_key(f"run_{n}"), mapping=mapping)  # type: ignore[arg-type]
    hub = EventHub(store)
    delays: list[float] = []
    written: list[float] = []
    live = 0
    """Followers that got the first event, written once all follow: on the live path."""

    async def follow(n: int) -> None:
        nonlocal live
        async for event in hub.follow(f"run_{n}", "0-0"):
            if event.type == "run.started":
                live += 1
            if event.type == "turn.started":  # written at the id's millisecond
                written.append(int(event.id.partition("-")[0]) / 1000)
                delays.append(time.time() - written[-1])

    gc.freeze()  # as the services do once started (`hypereyes.serving.serve`)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tasks = [asyncio.create_task(follow(n)) for n in range(followers)]
    await eventually(lambda: hub.followed == followers, timeout_s=120)
    started = events.RunStarted(attempt=1, worker=WORKER, turn=0)
    await asyncio.gather(*(store.emit(f"run_{n}", WORKER, started) for n in range(followers)))
    await eventually(lambda: live == followers, timeout_s=120)
    cpu_before = time.process_time()
    # Spawned, not forked: a fork would make this process copy its pages as it writes.
    writer = multiprocessing.get_context("spawn").Process(target=_writer, args=(url, followers))
    writer.start()
    await asyncio.gather(*tasks)
    writer.join()
    cpu = time.process_time() - cpu_before
    delivered = len(delays) + followers  # and one run.finished each
    await hub.aclose()
    listed = await redis.client_list()
    await redis.aclose()
    await pool.aclose()
    rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "p50_ms": statistics.median(delays) * 1000,
        "p99_ms": statistics.quantiles(delays, n=100)[98] * 1000,
        "events_per_s": len(written) / (max(written) - min(written)),
        "cpu_us_per_event": cpu / delivered * 1e6,
        "kb_per_follower": max(0, rss_after - rss_before) / followers,
        "connections": len(listed) - 1,  # less the writer's, gone; the listing's own counts
    }


async def eventually(condition: Callable[[], bool], *, timeout_s: float) -> None:
    async with asyncio.timeout(timeout_s):
        while not condition():  # noqa: ASYNC110 (a benchmark's start-up wait, polled)
            await asyncio.sleep(0.05)


def main() -> None:
    counts = [int(a) for a in sys.argv[1:]] or [1000, 5000, 10000]
    print(f"{TURNS} turns {TURN_S} s apart per run; one follower per run; pid {os.getpid()}")
    print("followers  events/s  delay p50  delay p99  CPU/event  memory/follower  connections")
    with redis_server() as url:
        for count in counts:
            r = asyncio.run(_measure(url, count))
            print(
                f"{count:9,}  {r['events_per_s']:8,.0f}  "
                f"{r['p50_ms']:6.1f} ms  {r['p99_ms']:6.1f} ms  "
                f"{r['cpu_us_per_event']:6.0f} µs  {r['kb_per_follower']:10.1f} kB  "
                f"{r['connections']:6.0f}"
            )


if __name__ == "__main__":
    main()
