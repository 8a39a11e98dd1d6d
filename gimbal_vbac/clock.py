"""Clocks: wall-clock monotonic time on the board, a virtual clock in the simulator.

Everything that stamps or schedules (latency, heartbeats, status polls, the watchdog) asks a
Clock, so the same controller code runs at wall-clock pace on hardware and as fast as the
machine allows, deterministically, in the simulator.
"""

from __future__ import annotations

import asyncio
import heapq
import math
import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Seconds on this clock's time base."""
        ...

    async def sleep(self, seconds: float) -> None:
        ...

    async def pause(self, seconds: float) -> None:
        """Wait ``seconds`` in the middle of the caller's own work (the controller holding a
        setpoint back a millisecond, ServoEstimate.write_holdoff_s)."""
        ...

    async def yield_to_loop(self) -> None:
        """Between two parts of the caller's own work, let every callback already due run
        (timers included) before the second part."""
        ...


class MonotonicClock:
    """time.monotonic(), the time base of V4L2 capture stamps."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds)

    async def pause(self, seconds: float) -> None:
        await asyncio.sleep(seconds)

    async def yield_to_loop(self) -> None:
        # Twice: asyncio runs, per loop iteration, the callbacks ready when it began, with the
        # timers due by then appended after them. One sleep(0) puts our continuation ahead
        # of a timer that fell due meanwhile; the second lets that timer run first.
        await asyncio.sleep(0)
        await asyncio.sleep(0)


class VirtualClock:
    """Virtual time, advanced by the simulator harness with :meth:`set` (and by the caller's
    own :meth:`pause`).

    ``sleep`` waits until the harness has moved the clock past the deadline, so timers
    (heartbeats, status polls, back-off) fire at the same virtual times in every run:
    a simulation is deterministic however fast the machine is.
    """

    def __init__(self, t0: float = 0.0):
        self._t = float(t0)
        self._waiters: list[tuple[float, int, asyncio.Future]] = []
        self._count = 0

    def now(self) -> float:
        return self._t

    def set(self, t: float) -> None:
        if t < self._t:
            raise ValueError(f"virtual clock cannot go back: {t} < {self._t}")
        self._t = float(t)
        while self._waiters and self._waiters[0][0] <= self._t:
            _, _, fut = heapq.heappop(self._waiters)
            if not fut.done():
                fut.set_result(None)

    def next_deadline(self) -> float:
        """Earliest pending sleep deadline (inf when nobody sleeps)."""
        while self._waiters and self._waiters[0][2].done():
            heapq.heappop(self._waiters)
        return self._waiters[0][0] if self._waiters else math.inf

    async def pause(self, seconds: float) -> None:
        """The caller's own time passing, as the harness's processing time does: virtual time
        moves on by ``seconds`` at once (timers due meanwhile fire; the simulated world runs
        on lazily, when it next sees bytes or a frame). A ``sleep`` here would wait for the
        harness, which waits for the caller: a deadlock."""
        if seconds > 0:
            self.set(self._t + seconds)
        await asyncio.sleep(0)

    async def yield_to_loop(self) -> None:
        """Nothing to let through on virtual time (nothing falls due while the caller works):
        a simulation's order of events stays the same."""

    async def sleep(self, seconds: float) -> None:
        if seconds <= 0:
            await asyncio.sleep(0)
            return
        fut = asyncio.get_running_loop().create_future()
        self._count += 1
        heapq.heappush(self._waiters, (self._t + seconds, self._count, fut))
        await fut
