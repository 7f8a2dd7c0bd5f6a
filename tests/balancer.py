"""A TCP round-robin balancer in front of service replicas, as a Kubernetes Service or
compose's DNS puts one in a deployment: each connection goes to the next replica that
accepts it, so a replica that is down is passed over; a replica killed mid-request resets
the connections it held. `drop_next` closes connections unanswered, as a node going away
does, for tests of a client's retries; `cut` resets every connection and refuses new ones
until `mend`, as a network partition between a client and its server does."""

import asyncio
import contextlib
import itertools
import threading
from collections.abc import Iterator

from hypereyes_harness.supervisor import free_port

CHUNK = 65_536


class Balancer:
    def __init__(self, backends: list[int]) -> None:
        self.port = free_port()
        self._backends = backends
        self._turn = itertools.cycle(range(len(backends)))
        self._drop = 0
        self._cut = False
        self._open_writers: set[asyncio.StreamWriter] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self.connections = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def drop_next(self, count: int) -> None:
        self._drop += count

    def cut(self) -> None:
        """Reset every open connection and refuse new ones, until `mend`."""
        self._cut = True
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._reset_open)

    def mend(self) -> None:
        self._cut = False

    def _reset_open(self) -> None:
        for writer in self._open_writers:
            writer.transport.abort()

    async def _open(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter] | None:
        for _ in self._backends:
            port = self._backends[next(self._turn)]
            with contextlib.suppress(OSError):
                return await asyncio.open_connection("127.0.0.1", port)
        return None

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        upstream = None if self._cut or self._take_drop() else await self._open()
        if upstream is None or self._cut:  # cut while connecting, too
            writer.transport.abort()  # a reset, as from a replica gone
            if upstream is not None:
                upstream[1].transport.abort()
            return
        up_reader, up_writer = upstream
        self._open_writers.add(writer)
        try:
            await asyncio.gather(_pipe(reader, up_writer), _pipe(up_reader, writer))
        except asyncio.CancelledError:  # the balancer stops: its connections end with it
            writer.transport.abort()
        finally:
            self._open_writers.discard(writer)
            writer.close()
            up_writer.close()

    def _take_drop(self) -> bool:
        if self._drop <= 0:
            return False
        self._drop -= 1
        return True

    @contextlib.contextmanager
    def running(self) -> Iterator["Balancer"]:
        """Serve from a thread of its own (its own event loop) until the block ends."""
        loop = self._loop = asyncio.new_event_loop()
        started = threading.Event()
        stop = asyncio.Event()

        async def main() -> None:
            server = await asyncio.start_server(self._serve, "127.0.0.1", self.port)
            started.set()
            async with server:
                await stop.wait()
            # Closed to new connections; the ones still open end with it, before its loop.
            while others := [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]:
                for task in others:
                    task.cancel()
                await asyncio.gather(*others, return_exceptions=True)

        thread = threading.Thread(target=loop.run_until_complete, args=(main(),), daemon=True)
        thread.start()
        if not started.wait(10):
            raise RuntimeError("the balancer did not start")
        try:
            yield self
        finally:
            loop.call_soon_threadsafe(stop.set)
            thread.join(10)
            loop.close()


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    """Copy one way until either side closes; a reset on one side resets the other."""
    try:
        while data := await reader.read(CHUNK):
            writer.write(data)
            await writer.drain()
        if writer.can_write_eof():
            writer.write_eof()
    except (ConnectionError, OSError):
        writer.transport.abort()
