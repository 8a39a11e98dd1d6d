"""The event loop's health measure: a periodic timer's lateness, window and whole-run figures."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from gimbal_vbac.service.loop_health import LoopHealth
from gimbal_vbac.telemetry import Telemetry


def test_window_and_run_figures_from_known_samples():
    h = LoopHealth(period_s=0.01, window_s=1.0)        # a window of 100 samples
    assert math.isnan(h.window()[0]) and h.run_summary()["loop_stall_max_ms"] is None
    samples_ms = [0.5] * 980 + [3.0] * 15 + [12.0, 20.0, 40.0, 80.0, 250.0]
    for x in samples_ms:
        h.record(x / 1e3)
    run = h.run_summary()
    assert run["loop_stall_samples"] == 1000
    assert run["loop_stall_max_ms"] == pytest.approx(250.0)
    # the 990th of 1000 sorted samples is 3.0 ms: its bin's upper edge is within 1 %
    assert 3.0 <= run["loop_stall_p99_ms"] <= 3.0 * 1.01 + 1e-9
    wmax, wp99 = h.window()                             # the last 100 samples only
    last = np.array(samples_ms[-100:])
    assert wmax == pytest.approx(250.0)
    assert wp99 == pytest.approx(np.percentile(last, 99))
    h.record(-0.0002)                                   # a hair early counts as 0, not < 0
    assert h.window()[0] == pytest.approx(250.0) and h.samples == 1001


def test_run_p99_of_a_frozen_loop_is_not_capped():
    h = LoopHealth()
    for x in [2000.0] * 50 + [1.0] * 50:                # half the samples are 2 s stalls
        h.record(x / 1e3)
    assert 2000.0 * 0.99 <= h.run_summary()["loop_stall_p99_ms"] <= 2000.0


def test_the_window_is_the_last_window_s_when_ticks_come_late():
    """Ticks 30 ms apart (20 ms late each) with a 100-sample, 1 s window: the window holds
    the last second (34 samples), not the last 100 samples (3 s); an old stall leaves it."""
    h = LoopHealth(period_s=0.01, window_s=1.0)
    h.record(0.300, t=0.0)                              # a 300 ms stall at t = 0
    for k in range(1, 60):
        h.record(0.020, t=0.03 * k)                     # t = 0.03 .. 1.77 s
    assert h.window()[0] == pytest.approx(20.0)         # the stall is over 1 s ago
    assert len(h._window) == 34                         # t = 0.78 .. 1.77 s
    assert h.run_summary()["loop_stall_max_ms"] == pytest.approx(300.0)   # the run keeps it


def test_window_rate_limit_returns_the_cached_figures():
    h = LoopHealth(period_s=0.01, window_s=1.0)
    h.record(0.001)
    first = h.window(now=10.0)
    for _ in range(100):
        h.record(0.5)
    assert h.window(now=10.05) == first                 # within 0.1 s: cached
    assert h.window(now=10.2)[0] == pytest.approx(500.0)


async def test_the_timer_sees_a_blocked_loop():
    h = LoopHealth(period_s=0.005)
    h.start()
    await asyncio.sleep(0.05)
    n = h.samples
    assert n >= 3                                       # it ticks
    time.sleep(0.08)                                    # hold the loop for 80 ms
    await asyncio.sleep(0.03)
    h.stop()
    assert h.max_ms >= 70.0                             # at least the block, less a period
    assert h.run_summary()["loop_stall_max_ms"] == pytest.approx(h.max_ms, abs=1e-3)
    k = h.samples
    await asyncio.sleep(0.03)
    assert h.samples == k                               # stopped


def test_telemetry_carries_the_figures_through_json():
    t = Telemetry(loop_stall_max_ms=12.345, loop_stall_p99_ms=1.5)
    back = Telemetry.from_json(t.to_json())
    assert back.loop_stall_max_ms == pytest.approx(12.345) and back.loop_stall_p99_ms == 1.5
    old = {k: v for k, v in Telemetry().to_json().items() if not k.startswith("loop_stall")}
    assert math.isnan(Telemetry.from_json(old).loop_stall_max_ms)


def test_the_startup_heap_is_frozen_once(monkeypatch):
    """Objects alive at the call leave the collector's generations (a full collection no
    longer walks them); garbage made before it is collected first, not frozen; objects made
    after it are collected as before; the second call does nothing."""
    import gc
    import weakref

    from gimbal_vbac.service import loop_health

    class Node:
        pass

    monkeypatch.setattr(loop_health, "_heap_frozen", False)
    kept = Node()
    dead = Node()
    dead.self = dead                                    # a cycle: only the collector frees it
    dead_ref = weakref.ref(dead)
    del dead
    try:
        assert loop_health.freeze_startup_heap() is True
        assert dead_ref() is None                       # collected, not frozen
        assert gc.get_freeze_count() > 0
        assert not any(o is kept for o in gc.get_objects())
        later = Node()
        later.self = later
        later_ref = weakref.ref(later)
        del later
        gc.collect()
        assert later_ref() is None                      # the collector still works
        frozen = gc.get_freeze_count()
        assert loop_health.freeze_startup_heap() is False
        assert gc.get_freeze_count() == frozen
    finally:
        gc.unfreeze()                                   # back to the generations
