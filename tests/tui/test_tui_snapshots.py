"""Snapshots of the main screen at the touchscreen size (60x20) and at 100x30, in HOLD and FAULT.

Deterministic: fixed telemetry from tests/fake_controller.py (no clocks, no random numbers);
the error sparkline is fed a fixed history before the picture is taken. After a deliberate
change of the look, regenerate with `pytest --snapshot-update tests/tui/test_tui_snapshots.py` and
look at the SVGs under tests/__snapshots__/ before committing them.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from fake_controller import FakeController, make_telemetry
from gimbal_vbac.telemetry import State
from gimbal_vbac.tui.app import GimbalApp

# Error history before the snapshot (px): a settling lock with one disturbance.
ERROR_PX = [9.5, 7.0, 5.1, 3.6, 2.5, 1.9, 1.5, 1.2, 1.1, 4.8, 6.2, 4.0, 2.6, 1.9, 1.6, 1.84]


def app_with_history(state: State) -> tuple[GimbalApp, callable]:
    final = make_telemetry(state)
    fake = FakeController(final)
    app = GimbalApp(fake)

    async def feed(pilot) -> None:
        await pilot.pause()                     # the main screen is mounted
        base = make_telemetry(State.HOLD)
        for i, e in enumerate(ERROR_PX):
            err = math.nan if state is State.FAULT and i >= len(ERROR_PX) - 4 else e
            fake.snap = dataclasses.replace(base, frame_index=500 + i, error_px=err)
            app.poll()
        fake.snap = final
        app.poll()
        await pilot.pause()

    return app, feed


@pytest.mark.parametrize("size", [(60, 20), (100, 30)], ids=["60x20", "100x30"])
@pytest.mark.parametrize("state", [State.HOLD, State.FAULT], ids=["hold", "fault"])
def test_main_screen(snap_compare, state, size):
    app, feed = app_with_history(state)
    assert snap_compare(app, terminal_size=size, run_before=feed)


# -- every other screen, at both sizes (issue 18): fixed telemetry, no clocks ------------------

class _StillTouch:
    """A touch source that never reports anything (the calibration screen's first step)."""

    name = "fixed test panel"
    multitouch = False
    x_range = (0.0, 4095.0)
    y_range = (0.0, 4095.0)

    async def events(self):
        import asyncio
        await asyncio.Event().wait()
        yield (0, 0, 0)

    def close(self) -> None:
        pass


def _open(screen: str):
    from fake_controller import FEEDFORWARD_PARAMS
    from gimbal_vbac.tui import _NotYet
    from gimbal_vbac.tui.keypad import KeypadScreen
    from gimbal_vbac.tui.screens import ConfirmStopScreen

    tel = make_telemetry(State.HOLD, views=("door", "window", "shelf"))
    if screen in ("gains-feedforward", "jog"):
        tel = make_telemetry(State.IDLE if screen == "jog" else State.HOLD, law="feedforward",
                             law_params=FEEDFORWARD_PARAMS)
    kw = {}
    if screen == "touch-calibration":
        kw["touch_source"] = _StillTouch()
    if screen == "main-starting":
        app = GimbalApp(_NotYet("/run/gimbal-vbac/control.sock"),
                        starting="waiting for the controller at /run/gimbal-vbac/control.sock")
    else:
        app = GimbalApp(FakeController(tel), config_path="/etc/gimbal-vbac/config.yaml",
                        log_where="/var/log/gimbal-vbac/controller.log", **kw)

    async def go(pilot) -> None:
        await pilot.pause()
        if screen == "menu":
            app.action_menu()
        elif screen == "views":
            app.action_views()
        elif screen == "keypad":
            app.push_screen(KeypadScreen("control.feedforward.correction_gain", "60"))
        elif screen.startswith("gains"):
            app.action_settings()
        elif screen == "jog":
            app.action_jog()
        elif screen == "log":
            app.add_event("state IDLE -> HOLD", tel)
            app.add_event("> hold", tel)
            app.add_event("< hold: ok (holding)", tel)
            app.action_show_log()
        elif screen == "confirm-stop":
            app.push_screen(ConfirmStopScreen())
        elif screen == "touch-calibration":
            app.action_calibrate_touch()
        await pilot.pause()
        await app.workers.wait_for_complete()
        await pilot.pause()

    return app, go


SCREENS = ["main-starting", "menu", "views", "keypad", "gains-proportional", "gains-feedforward",
           "jog", "log", "confirm-stop", "touch-calibration"]


@pytest.mark.parametrize("size", [(60, 20), (100, 30)], ids=["60x20", "100x30"])
@pytest.mark.parametrize("screen", SCREENS)
def test_screen(snap_compare, screen, size):
    app, go = _open(screen)
    assert snap_compare(app, terminal_size=size, run_before=go)
