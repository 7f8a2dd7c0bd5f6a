"""One way to hold an aiohttp client session: made on first use, since a session belongs
to the event loop that runs it, and closed with its owner.

Every client of ours with many requests in flight speaks aiohttp (the worker's policy and
search clients, the SerpAPI backend): httpx's pool scans every connection on each request
and response, about 15 ms of CPU per request at 256 connections against 0.3 ms for
aiohttp's (measured; docs/dependencies.md)."""

import aiohttp


class HttpSession:
    """`limit`: connections at once (0: no limit); requests past it wait for one.
    `headers`: sent with every request (a service token)."""

    def __init__(
        self, *, limit: int, timeout: aiohttp.ClientTimeout, headers: dict[str, str] | None = None
    ) -> None:
        self._limit = limit
        self._timeout = timeout
        self._headers = headers
        self._session: aiohttp.ClientSession | None = None

    def __call__(self) -> aiohttp.ClientSession:
        if self._session is None:
            self._session = aiohttp.ClientSession(
                connector=aiohttp.TCPConnector(limit=self._limit, limit_per_host=0),
                timeout=self._timeout,
                headers=self._headers,
                trust_env=False,
            )
        return self._session

    async def aclose(self) -> None:
        if self._session is not None:
            await self._session.close()
            self._session = None
