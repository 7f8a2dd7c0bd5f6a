"""One way to get an async Redis client: a bounded, blocking connection pool with timeouts."""

from redis.asyncio import BlockingConnectionPool, Redis

from hypereyes.settings import ServiceSettings


def create_redis(settings: ServiceSettings, *, name: str | None = None) -> "Redis":
    """A client whose pool never opens more than `REDIS_MAX_CONNECTIONS` connections.

    A caller that finds the pool exhausted waits up to `REDIS_POOL_TIMEOUT_S` instead of
    opening one more connection, so a burst can't exhaust the server's connection limit.
    Responses are bytes (image data lives in Redis too), so decode where text is expected.
    `name` names its connections in Redis's `CLIENT LIST` (which service holds how many).
    """
    pool = BlockingConnectionPool.from_url(
        settings.REDIS_URL,
        max_connections=settings.REDIS_MAX_CONNECTIONS,
        timeout=settings.REDIS_POOL_TIMEOUT_S,
        socket_timeout=settings.REDIS_SOCKET_TIMEOUT_S,
        socket_connect_timeout=settings.REDIS_SOCKET_TIMEOUT_S,
        health_check_interval=30,
        client_name=name,
    )
    return Redis(connection_pool=pool)


LUA_NOW_MS = """
local t = redis.call('TIME')
local now = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
"""
"""Prepended to a Lua script: `now`, the Redis server's clock in milliseconds, so that
every replica's scripts agree on time."""
