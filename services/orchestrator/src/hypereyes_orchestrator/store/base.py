"""What the runs' and the leases' halves of the store share: the Redis client, the scripts
registered once, the queue's acks and the server's clock."""

from hypereyes.redis_client import RedisClient
from hypereyes_orchestrator.store import scripts
from hypereyes_orchestrator.store.keys import (
    BUCKET_MS,
    DRAIN_WINDOW_MS,
    FINISHED,
    GROUP,
    RUN_TTL_S,
    STREAM,
)


class StoreBase:
    """`ttl_s`: how long a run, its events and its images are kept (`ORCH_RUN_TTL_S`)."""

    def __init__(self, redis: RedisClient, *, ttl_s: int = RUN_TTL_S) -> None:
        self.redis = redis
        self.ttl_s = ttl_s
        register = redis.register_script
        self._submit, self._bind = register(scripts.SUBMIT), register(scripts.BIND)
        self._start, self._checkpoint = register(scripts.START), register(scripts.CHECKPOINT)
        self._emit, self._release = register(scripts.EMIT), register(scripts.RELEASE)
        self._refund, self._keep = register(scripts.REFUND), register(scripts.KEEP)
        self._finish, self._cancel = register(scripts.FINISH), register(scripts.CANCEL)
        self._settle, self._admission = register(scripts.SETTLE), register(scripts.ADMISSION)

    async def drop(self, entry: str, *, ended_ms: int | None = None) -> None:
        """Ack and delete `entry` (none: a run cancelled as it was queued, its entry
        dropped when read); `ended_ms`: its run ended then, counted in the drain rate."""
        async with self.redis.pipeline(transaction=True) as pipe:
            if entry:
                pipe.xack(STREAM, GROUP, entry)
                pipe.xdel(STREAM, entry)
            if ended_ms is not None:
                done = f"{FINISHED}{ended_ms // BUCKET_MS}"
                pipe.incr(done)
                pipe.pexpire(done, DRAIN_WINDOW_MS + 2 * BUCKET_MS)
            await pipe.execute()

    async def now_ms(self) -> int:
        seconds, micros = await self.redis.time()
        return int(seconds) * 1000 + int(micros) // 1000
