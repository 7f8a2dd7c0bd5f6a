"""How one process follows many runs: delivery delay against the number of followers.

    PYTHONPATH=. .venv/bin/python services/orchestrator/bench/bench_follow.py [1000 5000 10000]

For each count, that many followers (each its own run, as waiting clients are) follow
through one `EventHub` in this process, over a pool of 16 connections to a private Redis;
another process writes each run's events (a turn every 0.5 s, as a fast policy would;
the runs' turns spread over that half second, not in step).
An entry's id is the Redis server's clock when it was written (the same machine's clock
here). Printed: delay from the write to the follower's read (p50, p99), this
process's CPU per delivered event, its memory per follower, and its Redis connections.
"""

import asyncio
import multiprocessing
import os
import resource
import statistics
import sys
import time
from collections.abc import Callable

from redis.asyncio import BlockingConnectionPool, Redis

from hypereyes_cli.supervisor import redis_server
from hypereyes_orchestrator import events
from hypereyes_orchestrator.api import RunResult
from hypereyes_orchestrator.follow import EventHub
from hypereyes_orchestrator.store import RunStore, events_key, run_key

TURNS = 4
TURN_S = 0.5


def _writer(url: str, runs: int) -> None:
    """Another process: every run's events, a turn each TURN_S."""

    async def write() -> None:
        redis = Redis.from_url(url)
        # Runs don't turn in step: each turn's writes are spread over its TURN_S.
        slices = 10
        for turn in range(TURNS):
            event = events.TurnStarted(turn=turn)
            fields = {"type": event.type, "data": event.model_dump_json()}
            for part in range(slices):
                began = time.monotonic()
                async with redis.pipeline(transaction=False) as pipe:
                    for n in range(part, runs, slices):
                        pipe.xadd(events_key(f"run_{n}"), fields)  # type: ignore[arg-type]
                    await pipe.execute()
                await asyncio.sleep(max(0.0, TURN_S / slices - (time.monotonic() - began)))
        async with redis.pipeline(transaction=False) as pipe:
            for n in range(runs):
                pipe.hset(run_key(f"run_{n}"), "status", "completed")
                pipe.xadd(events_key(f"run_{n}"), {"type": "run.finished", "data": _finished()})
            await pipe.execute()
        await redis.aclose()

    asyncio.run(write())


def _finished() -> str:
    result = RunResult.empty("cancelled", "the benchmark's end")
    return events.RunFinished.model_validate(result, from_attributes=True).model_dump_json()


async def _measure(url: str, followers: int) -> dict[str, float]:
    pool = BlockingConnectionPool.from_url(url, max_connections=16, timeout=30)
    redis = Redis(connection_pool=pool)
    await redis.flushall()
    store = RunStore(redis)
    for n in range(followers):
        await redis.hset(run_key(f"run_{n}"), mapping={"status": "running", "request": "{}"})
    hub = EventHub(store)
    delays: list[float] = []

    async def follow(n: int) -> None:
        async for event in hub.follow(f"run_{n}", "0-0"):
            if event.type == "turn.started":  # written at the id's millisecond
                delays.append(time.time() - int(event.id.partition("-")[0]) / 1000)

    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tasks = [asyncio.create_task(follow(n)) for n in range(followers)]
    await eventually(lambda: hub.followed == followers, timeout_s=120)
    cpu_before = time.process_time()
    writer = multiprocessing.Process(target=_writer, args=(url, followers))
    writer.start()
    await asyncio.gather(*tasks)
    writer.join()
    cpu = time.process_time() - cpu_before
    listed = await redis.client_list()
    await redis.aclose()
    rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "p50_ms": statistics.median(delays) * 1000,
        "p99_ms": statistics.quantiles(delays, n=100)[98] * 1000,
        "cpu_us_per_event": cpu / len(delays) * 1e6,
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
    print("followers  delay p50  delay p99  CPU/event  memory/follower  connections")
    with redis_server() as url:
        for count in counts:
            r = asyncio.run(_measure(url, count))
            print(
                f"{count:9,}  {r['p50_ms']:6.1f} ms  {r['p99_ms']:6.1f} ms  "
                f"{r['cpu_us_per_event']:6.0f} µs  {r['kb_per_follower']:10.1f} kB  "
                f"{r['connections']:6.0f}"
            )


if __name__ == "__main__":
    main()
