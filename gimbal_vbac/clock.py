"""Clocks: wall-clock monotonic time on the board, a virtual clock in the simulator.

Everything that stamps or schedules (latency, heartbeats, status polls, the watchdog) asks a
Clock, so the same controller code runs at wall-clock pace on hardware and as fast as the
machine allows, deterministically, in the simulator.
"""

from __future__ import annotations

import asyncio
import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Seconds on this clock's time base."""
        ...

    async def sleep(self, seconds: float) -> None:
        ...


class MonotonicClock:
    """time.monotonic(), the time base of V4L2 capture stamps."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds)


class VirtualClock:
    """Set by the simulator harness; sleeping yields to the event loop but takes no virtual time."""

    def __init__(self, t0: float = 0.0):
        self._t = float(t0)

    def now(self) -> float:
        return self._t

    def set(self, t: float) -> None:
        if t < self._t:
            raise ValueError(f"virtual clock cannot go back: {t} < {self._t}")
        self._t = float(t)

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(0)
