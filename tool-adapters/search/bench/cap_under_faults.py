"""The global search cap under faults: does it ever let more searches in flight than it
allows?

    PYTHONPATH=. .venv/bin/python tool-adapters/search/bench/cap_under_faults.py --minutes 8

Two search-adapter replicas on one Redis (append-only, as deployed) in front of the fake
SerpAPI with the reliability campaign's faults (a fifth of searches failing, 2 % hanging
past the adapters' timeout); clients keep batches of text and image searches going on
both replicas while a replica is SIGKILLed and started again every few seconds and Redis
is SIGKILLed and restarted on its file every 30 s. Printed, not asserted: every peak past
the cap the fake saw, with the searches in flight at that moment and the faults just
before; then the batches and upstream searches made, and the peak.
"""

import argparse
import asyncio
import io
import random
import tempfile
import time
from pathlib import Path

import httpx
from PIL import Image

from hypereyes_harness.faults import SEARCH_CAP, SERPAPI_FAULTS
from hypereyes_harness.procs import start_fake_serpapi, start_search_adapter
from hypereyes_harness.supervisor import Process, RedisServer, free_port
from hypereyes_search.api import Entry
from hypereyes_search.client import SearchClient, SearchClientError, image_bytes, text


def png(number: int) -> bytes:
    buffer = io.BytesIO()
    colour = (number % 256, number * 7 % 256, number * 13 % 256)
    Image.new("RGB", (64, 64), colour).save(buffer, "PNG")
    return buffer.getvalue()


class Run:
    def __init__(self, folder: Path, seconds: float) -> None:
        self.logs = folder / "logs"
        self.logs.mkdir()
        self.redis = RedisServer(folder / "redis", log_dir=self.logs)
        self.ends = time.monotonic() + seconds
        self.began = time.monotonic()
        self.ports = [free_port(), free_port()]
        self.adapters: list[Process | None] = [None, None]
        self.faults: list[tuple[float, str]] = []
        self.fake = ""
        self.searches = 0

    def start_adapter(self, number: int) -> None:
        env = {
            "REDIS_URL": self.redis.url,
            "SEARCH_BACKEND": "serpapi",
            "SERPAPI_API_KEY": "test-key",
            "SERPAPI_BASE_URL": self.fake,
            "SERPAPI_TIMEOUT_S": "1.5",
            "SERPAPI_BACKOFF_S": "0.05",
            "SERPAPI_BACKOFF_MAX_S": "1",
            "SEARCH_MAX_INFLIGHT": str(SEARCH_CAP),
            "SEARCH_URL_SIGNING_KEY": "cap-under-faults-key",
        }
        port = self.ports[number]
        self.adapters[number], _ = start_search_adapter(env, port, self.logs)

    def now(self) -> float:
        return time.monotonic() - self.began

    async def client(self) -> None:
        while time.monotonic() < self.ends:
            port = random.choice(self.ports)
            self.searches += 1
            number = self.searches
            entries: list[Entry] = [text(f"q{number}-{n}") for n in range(random.randint(1, 4))]
            if random.random() < 0.5:
                entries.append(image_bytes(png(number)))
            try:
                async with SearchClient(f"http://127.0.0.1:{port}") as search:
                    await search.search(entries, top_k=3)
            except SearchClientError:
                await asyncio.sleep(0.1)

    async def faults_play(self) -> None:
        last_redis = time.monotonic()
        while time.monotonic() < self.ends:
            await asyncio.sleep(random.uniform(3, 10))
            if time.monotonic() - last_redis > 30:
                last_redis = time.monotonic()
                self.faults.append((self.now(), "redis killed"))
                self.redis.kill()
                await asyncio.sleep(random.uniform(1, 3))
                await asyncio.to_thread(self.redis.start)
                continue
            number = random.randrange(2)
            self.faults.append((self.now(), f"adapter {number} killed"))
            adapter = self.adapters[number]
            if adapter is not None:
                adapter.kill()
            await asyncio.sleep(random.uniform(0.2, 2))
            await asyncio.to_thread(self.start_adapter, number)

    async def watch(self) -> None:
        seen: list[object] = []
        async with httpx.AsyncClient() as client:
            while time.monotonic() < self.ends + 5:
                stats = (await client.get(f"{self.fake}/_control/stats")).json()
                if stats["peak_inflight"] > SEARCH_CAP and stats["at_peak"] != seen:
                    seen = stats["at_peak"]
                    recent = [f for f in self.faults if self.now() - f[0] < 15]
                    print(f"PEAK {stats['peak_inflight']} at {self.now():.1f} s; faults: {recent}")
                    for flight in seen:
                        print(f"    {flight}")
                await asyncio.sleep(0.2)


async def main(seconds: float, clients: int) -> None:
    run = Run(Path(tempfile.mkdtemp(prefix="hx-cap-")), seconds)
    run.redis.start()
    fake, run.fake = start_fake_serpapi(None, 0, run.logs)
    httpx.post(f"{run.fake}/_control/config", json=SERPAPI_FAULTS).raise_for_status()
    try:
        for number in range(2):
            run.start_adapter(number)
        print(f"cap {SEARCH_CAP}, {clients} clients, {seconds:g} s; logs in {run.logs}")
        clients_going = (run.client() for _ in range(clients))
        await asyncio.gather(run.watch(), run.faults_play(), *clients_going)
        stats = httpx.get(f"{run.fake}/_control/stats").json()
        print(f"{run.searches} batches, {stats['requests']} upstream searches, peak ", end="")
        print(f"{stats['peak_inflight']} (cap {SEARCH_CAP}), {len(run.faults)} faults")
    finally:
        for adapter in run.adapters:
            if adapter is not None:
                adapter.stop()
        fake.stop()
        run.redis.stop()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--minutes", type=float, default=8)
    parser.add_argument("--clients", type=int, default=32)
    args = parser.parse_args()
    asyncio.run(main(args.minutes * 60, args.clients))
