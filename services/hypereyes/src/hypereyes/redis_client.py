"""One way to get an async Redis client, for a single Redis or a Redis Cluster.

Every key our services write names its shard with a hash tag where one operation (a Lua
script, a transaction) touches several keys: a run and its events share `{run id}`, the
queue's keys share `{runs}`, a key's limits share `{key id}`, a search result and its
lock share the result's key. On a cluster, data spreads over every shard by those tags;
on a single Redis they are just part of the names. docs/operations.md#redis-cluster.
"""

import asyncio
import contextlib
import contextvars
import random
from collections.abc import AsyncIterator
from typing import Any

import redis
from redis.asyncio import BlockingConnectionPool, ConnectionPool, Redis, RedisCluster
from redis.asyncio.cluster import ClusterPipeline
from redis.asyncio.retry import Retry
from redis.backoff import NoBackoff
from redis.exceptions import (
    AuthenticationError,
    ConnectionError,
    NoPermissionError,
    RedisError,
    ResponseError,
)

from hypereyes.settings import ServiceSettings

RedisClient = Redis | RedisCluster
"""What every service holds: `create_redis`'s client, of either kind."""


def create_redis(settings: ServiceSettings, *, name: str | None = None) -> RedisClient:
    """A client that never opens more than `REDIS_MAX_CONNECTIONS` connections (per node,
    on a cluster).

    A caller that finds the pool exhausted waits up to `REDIS_POOL_TIMEOUT_S` instead of
    opening one more connection, so a burst can't exhaust the server's connection limit.
    `REDIS_CLUSTER` picks the cluster client, whose `REDIS_URL` names any node (it finds
    the others). Responses are bytes (image data lives in Redis too), so decode where
    text is expected. `name` names its connections in Redis's `CLIENT LIST` (which
    service holds how many).
    """
    common: dict[str, Any] = {
        "max_connections": settings.REDIS_MAX_CONNECTIONS,
        "socket_timeout": settings.REDIS_SOCKET_TIMEOUT_S,
        "socket_connect_timeout": settings.REDIS_SOCKET_TIMEOUT_S,
        "health_check_interval": 30,
        "client_name": name,
    }
    if settings.REDIS_CLUSTER:
        # No command sent again on a connection error or timeout, as on a single Redis:
        # a write may have been done before its connection died (our callers retry where
        # that is safe). Redirections (MOVED, ASK) are still followed.
        return WaitingCluster.from_url(
            settings.REDIS_URL,
            pool_timeout_s=settings.REDIS_POOL_TIMEOUT_S,
            retry=Retry(NoBackoff(), 0),
            **common,
        )
    pool = BlockingConnectionPool.from_url(
        settings.REDIS_URL, timeout=settings.REDIS_POOL_TIMEOUT_S, **common
    )
    return Redis(connection_pool=pool)


class RedisAccessDenied(Exception):
    """Redis refused `REDIS_URL`'s credentials: a configuration error, not an outage."""


def check_access(settings: ServiceSettings) -> str | None:
    """At start: RedisAccessDenied when Redis refuses the URL's password or ACL user (a
    service would otherwise start and fail every request); else None, or why Redis could
    not be reached now (an outage the service rides out: it retries). No message holds
    the password."""
    client = redis.Redis.from_url(
        settings.REDIS_URL,
        socket_timeout=settings.REDIS_SOCKET_TIMEOUT_S,
        socket_connect_timeout=settings.REDIS_SOCKET_TIMEOUT_S,
    )
    user = client.connection_pool.connection_kwargs.get("username") or "default"
    try:
        client.ping()
    except (AuthenticationError, NoPermissionError, ResponseError) as exc:
        raise RedisAccessDenied(
            f"Redis refused REDIS_URL's credentials (user {user!r}): {exc}; check the "
            "password (or the ACL user and its permissions) in REDIS_URL"
        ) from None
    except RedisError as exc:
        return f"Redis is not reachable yet ({type(exc).__name__}); the service retries"
    finally:
        client.close()
    return None


_HOLDING: contextvars.ContextVar[bool] = contextvars.ContextVar("hx_redis_holding", default=False)


class WaitingCluster(RedisCluster):
    """redis-py's cluster client, whose callers wait for a connection as a
    `BlockingConnectionPool`'s do, rather than fail at once (`MaxConnectionsError`): a
    gateway's thousands of waiting clients share a few connections. At most
    `max_connections` commands or pipelines are in flight, and each holds at most one
    connection per node, so no node's pool runs out."""

    def __init__(self, *args: Any, pool_timeout_s: float, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._pool_timeout_s = pool_timeout_s
        self._free = asyncio.Semaphore(kwargs.get("max_connections", 100))

    @contextlib.asynccontextmanager
    async def connection_slot(self) -> AsyncIterator[None]:
        if _HOLDING.get():  # a pipeline retrying its commands one by one: its own slot
            yield
            return
        try:
            # Not `asyncio.wait_for`: on Python 3.11 it swallows a cancel that comes as the
            # semaphore is acquired, and a cancelled caller would then go on for good.
            async with asyncio.timeout(self._pool_timeout_s):
                await self._free.acquire()
        except TimeoutError:
            raise ConnectionError("no Redis connection came free in time") from None
        token = _HOLDING.set(True)
        try:
            yield
        finally:
            _HOLDING.reset(token)
            self._free.release()

    async def execute_command(self, *args: Any, **kwargs: Any) -> Any:
        async with self.connection_slot():
            return await super().execute_command(*args, **kwargs)

    def pipeline(self, transaction: Any | None = None, shard_hint: Any | None = None) -> Any:
        if shard_hint:
            return super().pipeline(transaction, shard_hint)
        return _WaitingPipeline(self, transaction)  # type: ignore[abstract]


class _WaitingPipeline(ClusterPipeline):
    cluster_client: WaitingCluster

    async def execute(self, raise_on_error: bool = True, allow_redirections: bool = True) -> Any:
        async with self.cluster_client.connection_slot():
            return await super().execute(raise_on_error, allow_redirections)


async def pubsub_node(redis: RedisClient) -> Redis:
    """A client for pub/sub: the client itself, or on a cluster one of its primaries,
    picked at random (a message published on any node reaches every node's subscribers,
    so one connection hears every channel). Close it after use if it is not `redis`."""
    if isinstance(redis, Redis):
        return redis
    await redis.initialize()
    node = random.choice(redis.get_primaries())
    kwargs = {k: v for k, v in node.connection_kwargs.items() if k in _NODE_KWARGS}
    pool = ConnectionPool(connection_class=node.connection_class, **kwargs)
    return Redis(connection_pool=pool)


_NODE_KWARGS = {
    "host",
    "port",
    "username",
    "password",
    "credential_provider",
    "client_name",
    "socket_timeout",
    "socket_connect_timeout",
    "health_check_interval",
    "ssl_ca_certs",
    "ssl_certfile",
    "ssl_keyfile",
    "ssl_cert_reqs",
    "ssl_check_hostname",
}
"""What a cluster node's connections were made with that a plain client takes too."""


LUA_NOW_MS = """
local t = redis.call('TIME')
local now = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
"""
"""Prepended to a Lua script: `now`, the Redis server's clock in milliseconds, so that
every replica's scripts agree on time."""
