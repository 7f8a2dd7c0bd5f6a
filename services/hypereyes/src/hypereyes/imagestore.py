"""Image bytes shared between services in Redis, addressed by content (`hx:img:{sha256}`)."""

from hypereyes.images import content_hash
from hypereyes.redis_client import RedisClient

KEY_PREFIX = "hx:img:"


class ImageStore:
    def __init__(self, redis: RedisClient, *, ttl_s: int) -> None:
        self._redis = redis
        self._ttl_s = ttl_s

    @staticmethod
    def key(sha256: str) -> str:
        return KEY_PREFIX + sha256

    async def put(self, data: bytes) -> str:
        """Store `data` (refreshing its TTL when already there) and return its sha256."""
        sha = content_hash(data)
        await self._redis.set(self.key(sha), data, ex=self._ttl_s)
        return sha

    async def get(self, sha256: str) -> bytes | None:
        data = await self._redis.get(self.key(sha256))
        return data if isinstance(data, bytes) else None
