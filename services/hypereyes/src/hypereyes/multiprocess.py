"""One service, several processes on one port (uvicorn's workers): their metrics as one.

prometheus-client's multiprocess mode: each process writes its samples to memory-mapped
files in `PROMETHEUS_MULTIPROC_DIR`, and whichever process a scrape lands on serves them
all, merged — counters and histograms summed, gauges as their `multiprocess_mode` says
(`livesum`: over the live processes). The variable must be set before a process imports
prometheus_client, so the supervisor sets it (`shared_samples`) and its workers inherit it.

The `process_*` figures (CPU, memory, file descriptors) are the service's: summed over the
live processes that write there, read from /proc, so a dashboard's CPU by job stays true.
"""

import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import ClassVar

from prometheus_client import REGISTRY, CollectorRegistry, Metric
from prometheus_client.multiprocess import MultiProcessCollector, mark_process_dead
from prometheus_client.process_collector import ProcessCollector
from prometheus_client.registry import Collector

ENV = "PROMETHEUS_MULTIPROC_DIR"
_PID = re.compile(r"_(\d+)\.db$")


@contextlib.contextmanager
def shared_samples() -> Iterator[Path]:
    """In the supervisor, around its workers' lives: an empty folder for their samples
    (the one `PROMETHEUS_MULTIPROC_DIR` names, emptied; else a new one, removed after)."""
    named = os.environ.get(ENV)
    if not named:
        made = Path(tempfile.mkdtemp(prefix="hypereyes-metrics-"))
        os.environ[ENV] = str(made)
        try:
            yield made
        finally:
            shutil.rmtree(made, ignore_errors=True)
        return
    folder = Path(named)
    folder.mkdir(parents=True, exist_ok=True)
    # Samples of an earlier start would be added to this one's.
    for stale in folder.glob("*.db"):
        stale.unlink()
    yield folder


def registry() -> CollectorRegistry:
    """What `/metrics` serves: this process's registry, or, when the service runs as
    several processes, all of theirs merged."""
    folder = os.environ.get(ENV)
    if not folder:
        return REGISTRY
    merged = CollectorRegistry()
    merged.register(_Service(Path(folder)))
    return merged


def _alive(pid: int) -> bool:
    return Path(f"/proc/{pid}").exists()


class _Service(Collector):
    """The samples of the processes writing to `folder`, merged; their `process_*`
    summed (the start time: the earliest; the descriptor limit: the highest)."""

    _COMBINE: ClassVar[dict[str, Callable[[list[float]], float]]] = {
        "process_start_time_seconds": min,
        "process_max_fds": max,
    }

    def __init__(self, folder: Path) -> None:
        self._folder = folder
        self._samples = MultiProcessCollector(None, path=str(folder))  # type: ignore[no-untyped-call]

    def _pids(self) -> list[int]:
        pids = {int(m[1]) for name in os.listdir(self._folder) if (m := _PID.search(name))}
        live = sorted(pid for pid in pids if _alive(pid))
        for dead in pids.difference(live):
            # A restarted worker's gauges must not count on; its counters still do.
            mark_process_dead(dead, str(self._folder))  # type: ignore[no-untyped-call]
        return live

    def collect(self) -> Iterator[Metric]:
        live = self._pids()  # first: a dead process's gauges are dropped before the merge
        yield from self._samples.collect()  # type: ignore[no-untyped-call]
        merged: dict[str, tuple[Metric, list[float]]] = {}
        for pid in live:
            for family in _process(pid).collect():
                for sample in family.samples:
                    merged.setdefault(sample.name, (family, []))[1].append(sample.value)
        for name, (family, values) in merged.items():
            combined = Metric(family.name, family.documentation, family.type)
            combined.add_sample(name, {}, self._COMBINE.get(name, sum)(values))
            yield combined


def _process(pid: int) -> ProcessCollector:
    return ProcessCollector(pid=lambda: pid, registry=None)
