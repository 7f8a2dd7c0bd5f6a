"""The fault schedule: drawn from a seed, printed, replayed the same from the same seed.

Each fault names a slot (worker 2, gateway 1), not a process: the schedule is the same on
every replay whatever the processes' timings; what is in the slot then takes the fault.
Faults on one slot happen one after another (a worker is not killed while it is paused)."""

import asyncio
import contextlib
import os
import random
import signal
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, get_args

from hypereyes_harness.supervisor import Process
from tests.chaos.stack import ADAPTERS, GATEWAYS, VISIBILITY_TIMEOUT_S, WORKERS, ChaosStack

Kind = Literal[
    "worker.kill",
    "worker.term",
    "worker.pause",
    "adapter.kill",
    "gateway.kill",
    "policy.burst",
    "redis.kill",
]
KINDS: tuple[Kind, ...] = get_args(Kind)
SLOTS: dict[Kind, int] = {
    "worker.kill": WORKERS,
    "worker.term": WORKERS,
    "worker.pause": WORKERS,
    "adapter.kill": ADAPTERS,
    "gateway.kill": GATEWAYS,
    "policy.burst": 1,
    "redis.kill": 1,
}
HOLD_S: dict[Kind, tuple[float, float]] = {
    "worker.kill": (0, 0),  # its replacement starts at once, as a Deployment's would
    "worker.term": (0, 0),  # the replacement starts while it drains (a rolling update)
    "worker.pause": (VISIBILITY_TIMEOUT_S + 1, VISIBILITY_TIMEOUT_S + 4),
    "adapter.kill": (0.5, 3),
    "gateway.kill": (0.5, 3),
    "policy.burst": (3, 6),
    "redis.kill": (1, 3),
}
BURSTS = ("500", "429", "503", "slow")
"""A policy burst: 70 % of answers that status, or half of them 6 s slow (past the
workers' policy timeout)."""


@dataclass(frozen=True)
class Fault:
    at_s: float
    kind: Kind
    slot: int
    hold_s: float
    burst: str = ""

    @property
    def target(self) -> str:
        return (
            self.kind.split(".")[0]
            if SLOTS[self.kind] == 1
            else f"{self.kind.split('.')[0]}-{self.slot + 1}"
        )

    def __str__(self) -> str:
        what = f"{self.kind:<13} {self.target:<10}"
        hold = f" for {self.hold_s:.1f} s" if self.hold_s else ""
        burst = f" ({self.burst})" if self.burst else ""
        return f"+{self.at_s:5.1f} s  {what}{hold}{burst}"


@dataclass(frozen=True)
class Plan:
    runs: int
    window_s: float
    """Asks arrive over this long; the faults happen inside it."""
    faults: dict[Kind, int]


FULL = Plan(
    runs=120,
    window_s=70,
    faults={
        "worker.kill": 3,
        "worker.term": 2,
        "worker.pause": 3,
        "adapter.kill": 2,
        "gateway.kill": 2,
        "policy.burst": 3,
        "redis.kill": 1,
    },
)
CI = Plan(runs=36, window_s=30, faults={kind: 1 for kind in KINDS})


def schedule(plan: Plan, rng: random.Random) -> list[Fault]:
    faults = []
    for kind in KINDS:  # a fixed order of draws: the same seed, the same schedule
        for _ in range(plan.faults.get(kind, 0)):
            # Redis once, mid-campaign, with runs in every stage around it.
            span = (0.35, 0.65) if kind == "redis.kill" else (0.08, 0.85)
            faults.append(
                Fault(
                    at_s=round(rng.uniform(*span) * plan.window_s, 1),
                    kind=kind,
                    slot=rng.randrange(SLOTS[kind]),
                    hold_s=round(rng.uniform(*HOLD_S[kind]), 1),
                    burst=rng.choice(BURSTS) if kind == "policy.burst" else "",
                )
            )
    return sorted(faults, key=lambda f: f.at_s)


@dataclass
class Injector:
    """Plays a schedule on a stack; `say` prints each fault as it happens."""

    stack: ChaosStack
    say: Callable[[str], None]
    started: float = field(default_factory=time.monotonic)
    drained: list[Process] = field(default_factory=list)
    """Workers sent SIGTERM: they finish draining on their own, stopped at the end."""
    _locks: defaultdict[str, asyncio.Lock] = field(
        default_factory=lambda: defaultdict(asyncio.Lock)
    )

    async def play(self, faults: list[Fault]) -> None:
        await asyncio.gather(*(self._at(fault) for fault in faults))

    async def _at(self, fault: Fault) -> None:
        await asyncio.sleep(max(0.0, self.started + fault.at_s - time.monotonic()))
        async with self._locks[fault.target]:
            self.say(f"{time.monotonic() - self.started:6.1f} s  {fault}")
            await self._inject(fault)

    async def _inject(self, fault: Fault) -> None:
        stack = self.stack
        match fault.kind:
            case "worker.kill":
                slot = stack.workers[fault.slot]
                assert slot.process is not None
                await asyncio.to_thread(slot.process.kill)
                await stack.start_worker(slot)
            case "worker.term":
                slot = stack.workers[fault.slot]
                assert slot.process is not None
                _signal(slot.process, signal.SIGTERM)
                self.drained.append(slot.process)
                await stack.start_worker(slot)
            case "worker.pause":
                slot = stack.workers[fault.slot]
                assert slot.process is not None
                process = slot.process
                _signal(process, signal.SIGSTOP)
                try:
                    await asyncio.sleep(fault.hold_s)
                finally:
                    _signal(process, signal.SIGCONT)
            case "adapter.kill" | "gateway.kill":
                slots = stack.adapters if fault.kind == "adapter.kill" else stack.gateways
                slot = slots[fault.slot]
                assert slot.process is not None
                await asyncio.to_thread(slot.process.kill)
                await asyncio.sleep(fault.hold_s)
                start = stack.start_adapter if fault.kind == "adapter.kill" else stack.start_gateway
                await start(slot)
            case "policy.burst":
                burst = (
                    {"slow_rate": 0.5, "slow_ms": 6000}
                    if fault.burst == "slow"
                    else {"error_rate": 0.7, "error_status": int(fault.burst)}
                )
                await stack.set_policy_faults(**burst)
                await asyncio.sleep(fault.hold_s)
                await stack.set_policy_faults()
            case "redis.kill":
                await stack.kill_redis()
                await asyncio.sleep(fault.hold_s)
                await stack.start_redis()

    def stop(self) -> None:
        for process in self.drained:
            process.stop()


def _signal(process: Process, signum: signal.Signals) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.popen.pid, signum)
