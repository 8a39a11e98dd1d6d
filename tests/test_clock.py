import asyncio

import pytest

from gimbal_vbac.clock import MonotonicClock, VirtualClock


async def test_virtual_sleep_wakes_in_deadline_order():
    clock = VirtualClock()
    woke = []

    async def sleeper(name, d):
        await clock.sleep(d)
        woke.append((name, clock.now()))

    tasks = [asyncio.create_task(sleeper("b", 0.2)), asyncio.create_task(sleeper("a", 0.1))]
    await asyncio.sleep(0)
    assert clock.next_deadline() == pytest.approx(0.1)
    clock.set(0.15)
    await asyncio.sleep(0)
    assert woke == [("a", 0.15)]
    clock.set(1.0)
    await asyncio.gather(*tasks)
    assert woke == [("a", 0.15), ("b", 1.0)]


def test_virtual_clock_never_goes_back():
    clock = VirtualClock(2.0)
    with pytest.raises(ValueError, match="cannot go back"):
        clock.set(1.0)


async def test_monotonic_clock_sleeps():
    c = MonotonicClock()
    t0 = c.now()
    await c.sleep(0.01)
    assert c.now() - t0 >= 0.009


def test_virtual_pause_moves_time_on_and_fires_the_timers_due():
    """A pause is the caller's own time passing (the controller holding a setpoint back): the
    virtual clock moves on at once -- a sleep would wait for the harness, which waits for the
    caller -- and a timer due meanwhile fires."""
    async def main():
        clock = VirtualClock(1.0)
        fired = []

        async def timer():
            await clock.sleep(0.001)
            fired.append(clock.now())
        task = asyncio.ensure_future(timer())
        await asyncio.sleep(0)
        await clock.pause(0.0015)
        assert clock.now() == pytest.approx(1.0015)
        await task
        assert fired == [pytest.approx(1.0015)]
        await clock.pause(0.0)
        assert clock.now() == pytest.approx(1.0015)
    asyncio.run(main())


async def test_yield_to_loop_lets_a_timer_that_fell_due_run_first():
    """MonotonicClock.yield_to_loop between two parts of a callback's work: a timer that fell
    due during the first part runs before the second (one asyncio.sleep(0) is not enough:
    asyncio runs the continuation ahead of timers that fell due in the same iteration)."""
    import time as _time

    async def work(pause) -> list:
        order = []
        await asyncio.sleep(0)
        # (set here, in the callback that then works past its due time: it cannot fall due
        # before this callback began, however late the process runs)
        asyncio.get_running_loop().call_later(0.001, order.append, "timer")
        _time.sleep(0.005)                 # part one, busy past the timer's due time
        order.append("one")
        await pause()
        order.append("two")
        await asyncio.sleep(0.01)
        return order

    assert await work(MonotonicClock().yield_to_loop) == ["one", "timer", "two"]
    assert await work(lambda: asyncio.sleep(0)) == ["one", "two", "timer"]
