"""How late the controller's event loop runs: a periodic timer's lateness (docs/performance.md).

Everything the controller does -- the frame loop, the serial link, the control socket -- runs
in one asyncio event loop. Anything that holds the loop (a request flood parsed without a
yield, a slow callback) delays every other task, the watchdog notification included. A timer
due every ``period_s`` measures that directly: the time between when it was due and when the
loop ran it is how long the loop was held. Measured with ``loop.time()`` (the loop's
monotonic wall clock) also on the simulator's virtual clock: a stall is wall time during
which the loop ran nothing else, whatever clock the controller's frames are stamped on.

:class:`LoopHealth` keeps the lateness of the last ``window_s`` for telemetry (max and p99)
and a fixed-size histogram of the whole run for the sim report, so memory stays bounded
however long the process runs.

:func:`freeze_startup_heap` keeps the garbage collector's full collections off the loop's
back: the controller calls it once its start-up heap is built.
"""

from __future__ import annotations

import asyncio
import gc
import math
from collections import deque

import numpy as np

__all__ = ["LoopHealth", "LOOP_HEALTH_PERIOD_S", "LOOP_HEALTH_WINDOW_S", "freeze_startup_heap"]

# 10 ms: fine enough to see a stall of one 22 ms frame period at 45 Hz, coarse enough to
# cost nothing (one callback; ~100 per second).
LOOP_HEALTH_PERIOD_S = 0.010
# Telemetry's figures cover the last 5 s by the clock (at most 500 samples: when every tick
# is on time, p99 is the 5th largest).
LOOP_HEALTH_WINDOW_S = 5.0
# The whole-run histogram: 1 % wide logarithmic bins from 0.01 ms to 100 s (1621 bins), so
# p99 is known to 1 % from a tiny stall to a frozen loop; the exact maximum is kept apart.
_BIN_LO_MS = 0.01
_BIN_RATIO = 1.01
_BINS = int(math.ceil(math.log(1e7) / math.log(_BIN_RATIO))) + 1
_LOG_RATIO = math.log(_BIN_RATIO)
# Telemetry asks for the window's figures once per frame; they are recomputed at most this
# often (a percentile per frame would cost as much as the rest of the snapshot).
_SUMMARY_PERIOD_S = 0.1


_heap_frozen = False


def freeze_startup_heap() -> bool:
    """Collect, then move every object alive now out of the collector's reach (``gc.freeze``);
    once per process (the first call; returns True then).

    Why: a full (generation 2) collection walks every tracked object with the GIL held. In the
    simulator that is ~42 000 objects (modules, the config, the world, OpenCV and numpy
    wrappers) and 20-30 ms, a loop stall of that size every few seconds, more often while a
    storm of connections promotes short-lived objects (tools/loop_profile.py;
    docs/performance.md section 7). Objects of the start-up heap live for the whole run, so
    the collector has nothing to find among them; objects created later are collected as
    before. Once per process: a second controller in the same process (the tests) would only
    pay another full collection for it."""
    global _heap_frozen
    if _heap_frozen:
        return False
    _heap_frozen = True
    gc.collect()
    gc.freeze()
    return True


class LoopHealth:
    """Lateness samples of a periodic event-loop timer. ``start()`` in the loop to measure;
    :meth:`record` takes one sample (seconds) and is what the timer calls."""

    def __init__(self, period_s: float = LOOP_HEALTH_PERIOD_S,
                 window_s: float = LOOP_HEALTH_WINDOW_S):
        self.period_s = float(period_s)
        self.window_s = float(window_s)
        # The last window_s of samples, and when each was taken. Late ticks come less often
        # than one per period, so a count alone would reach back further than window_s (500
        # ticks took 6-7 s under load); the count bounds the memory.
        n = max(1, int(round(window_s / period_s)))
        self._window: deque[float] = deque(maxlen=n)
        self._window_t: deque[float] = deque(maxlen=n)
        self._hist = np.zeros(_BINS, np.int64)
        self.samples = 0
        self.max_ms = 0.0
        self._handle: asyncio.TimerHandle | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._due = 0.0
        self._cache: tuple[float, float] = (math.nan, math.nan)
        self._cache_t = -math.inf

    # ---------------------------------------------------------------- the timer
    def start(self) -> None:
        """Start the timer in the running loop (again after :meth:`stop`)."""
        self.stop()
        self._loop = asyncio.get_running_loop()
        self._due = self._loop.time() + self.period_s
        self._handle = self._loop.call_at(self._due, self._tick)

    def stop(self) -> None:
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None

    def _tick(self) -> None:
        loop = self._loop
        assert loop is not None
        now = loop.time()
        self.record(now - self._due, now)
        # The next tick is due one period after this one ran: a stall counts once, as one
        # late sample, not as a burst of catch-up ticks.
        self._due = now + self.period_s
        self._handle = loop.call_at(self._due, self._tick)

    # ---------------------------------------------------------------- samples
    def record(self, late_s: float, t: float | None = None) -> None:
        """One lateness sample in seconds (negative: the loop ran the timer a hair early),
        taken at ``t`` (the loop's clock; samples older than window_s then leave the
        window). Without ``t`` the window is the last window_s / period_s samples."""
        late_ms = max(0.0, float(late_s) * 1e3)
        self._window.append(late_ms)
        self._window_t.append(math.nan if t is None else t)
        if t is not None:
            while t - self._window_t[0] > self.window_s:
                self._window.popleft()
                self._window_t.popleft()
        k = 0 if late_ms <= _BIN_LO_MS else int(math.log(late_ms / _BIN_LO_MS) / _LOG_RATIO) + 1
        self._hist[min(k, _BINS - 1)] += 1
        self.samples += 1
        if late_ms > self.max_ms:
            self.max_ms = late_ms

    def window(self, now: float | None = None) -> tuple[float, float]:
        """(max, p99) lateness in ms over the last window; NaN before the first sample.

        ``now`` (any monotonic seconds) rate-limits the recomputation to every 0.1 s."""
        if now is not None and now - self._cache_t < _SUMMARY_PERIOD_S:
            return self._cache
        if self._window:
            a = np.fromiter(self._window, float, len(self._window))
            self._cache = (float(a.max()), float(np.percentile(a, 99)))
        else:
            self._cache = (math.nan, math.nan)
        self._cache_t = now if now is not None else -math.inf
        return self._cache

    def run_summary(self) -> dict[str, float | int | None]:
        """The whole run: ``loop_stall_max_ms`` (exact), ``loop_stall_p99_ms`` (the upper
        edge of its 1 % bin, at most the maximum) and the number of samples."""
        if self.samples == 0:
            return {"loop_stall_max_ms": None, "loop_stall_p99_ms": None,
                    "loop_stall_samples": 0}
        cum = np.cumsum(self._hist)
        k = int(np.searchsorted(cum, math.ceil(0.99 * self.samples)))
        p99 = min(_BIN_LO_MS * _BIN_RATIO ** k, self.max_ms)
        return {"loop_stall_max_ms": round(self.max_ms, 3), "loop_stall_p99_ms": round(p99, 3),
                "loop_stall_samples": self.samples}
