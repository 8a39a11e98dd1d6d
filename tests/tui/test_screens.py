"""Pilot tests of the touch screens (issue 18, item 2 and 3): the menu reaches every action,
the gains screen tunes exactly the running law's keys and saves to the controller's config,
the jog screen sends speed-limited jog steps and says when the gimbal is not holding."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from fake_controller import FEEDFORWARD_PARAMS, FakeController, make_telemetry
from gimbal_vbac.config import load_config
from gimbal_vbac.telemetry import Command, CommandKind, CommandResult, State
from gimbal_vbac.tui.app import GimbalApp
from gimbal_vbac.tui.gains import GainsScreen
from gimbal_vbac.tui.jog import JogScreen
from gimbal_vbac.tui.keypad import KeypadScreen
from gimbal_vbac.tui.screens import LogScreen, MenuScreen, ViewsScreen
from gimbal_vbac.tui.touch_calibrate import TouchCalibrationScreen

from test_tui import settle, type_on_keypad

SIZE = (60, 20)
SIZES = pytest.mark.parametrize("size", [(60, 20), (100, 30)], ids=["60x20", "100x30"])
REPO = Path(__file__).resolve().parents[2]


def min_button_rows(screen) -> int:
    from textual.widgets import Button
    return min(b.region.height for b in screen.query(Button) if b.display and b.region.height)


@pytest.mark.parametrize("item, check", [
    ("views", lambda app, fake: isinstance(app.screen, ViewsScreen)),
    ("jog", lambda app, fake: isinstance(app.screen, JogScreen)),
    ("gains", lambda app, fake: isinstance(app.screen, GainsScreen)),
    ("servos", lambda app, fake: fake.commands == [Command(CommandKind.DISABLE)]),
    ("plot", lambda app, fake: app.main_screen.show_plot),
    ("log", lambda app, fake: isinstance(app.screen, LogScreen)),
    ("touch", lambda app, fake: isinstance(app.screen, TouchCalibrationScreen)),
    ("back", lambda app, fake: app.screen is app.main_screen and not fake.commands),
])
@SIZES
async def test_the_menu_reaches_every_footer_action_with_big_targets(item, check, size):
    fake = FakeController(make_telemetry(State.HOLD))
    app = GimbalApp(fake)
    async with app.run_test(size=size) as pilot:
        await pilot.pause()
        assert min_button_rows(app.main_screen) >= 3
        assert await pilot.click("#menu")
        await pilot.pause()
        assert isinstance(app.screen, MenuScreen) and min_button_rows(app.screen) >= 3
        assert await pilot.click(f"#menu-{item}")
        await settle(pilot)
        assert check(app, fake)
        assert min_button_rows(app.screen) >= 3


async def test_menu_quit_leaves_the_ui():
    app = GimbalApp(FakeController(make_telemetry(State.HOLD)))
    async with app.run_test(size=SIZE) as pilot:
        await pilot.click("#menu")
        await pilot.pause()
        await pilot.click("#menu-quit")
        await pilot.pause()
    assert app.return_code in (None, 0)


FF_CONFIG = """\
calibration:
  file: {calib}
control:
  law: feedforward   # ours
  feedforward:
    correction_gain: 60.0   # tuned on the bench
    filter_hz: 5.0
"""


def ff_app(tmp_path, result=None, **kw):
    cfg = tmp_path / "gimbal.yaml"
    cfg.write_text(FF_CONFIG.format(calib=REPO / "calib" / "sim_640x480.yaml"))
    fake = FakeController(make_telemetry(State.HOLD, law="feedforward",
                                         law_params=dict(FEEDFORWARD_PARAMS)), result=result)
    return GimbalApp(fake, config_path=cfg, **kw), fake, cfg


@SIZES
async def test_gains_of_the_feedforward_law_are_its_own_keys_stepped_and_saved(tmp_path, size):
    app, fake, cfg = ff_app(tmp_path)
    async with app.run_test(size=size) as pilot:
        await pilot.press("g")
        await pilot.pause()
        scr = app.screen
        assert isinstance(scr, GainsScreen)
        assert "law feedforward · control.feedforward" in str(scr.query_one("#settings-title").render())
        rows = [r.id.removeprefix("row-") for r in scr.query(".gain-row")]
        assert rows == ["correction_gain", "filter_hz", "camera_latency_s", "actuation_delay_s",
                        "servo_lag_s", "transport_delay_s", "latency_compensation"]
        assert not scr.query("#lambda0-value")            # the P law's lambda is not offered
        for _ in range(3):
            assert await pilot.click("#correction_gain-dec")   # 60 -> 45 in steps of 5
            await pilot.pause(0.1)                             # a finger's pace
        assert scr.values["correction_gain"] == 45.0
        await type_on_keypad(pilot, "#filter_hz-value", "2.5")
        assert await pilot.click("#apply")
        await settle(pilot)
        assert scr.status_text == f"applied and saved to {cfg}"
    assert fake.commands == [Command(CommandKind.SET_FEEDFORWARD,
                                     {"correction_gain": 45.0, "filter_hz": 2.5})]
    assert fake.snap.law_params["correction_gain"] == 45.0
    c = load_config(cfg).control.feedforward
    assert (c.correction_gain, c.filter_hz, c.servo_lag_s) == (45.0, 2.5, 0.02)
    text = cfg.read_text()
    assert "correction_gain: 45.0   # tuned on the bench" in text and "# ours" in text


async def test_gains_refuse_what_the_schema_refuses(tmp_path):
    app, fake, cfg = ff_app(tmp_path)
    before = cfg.read_text()
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("g")
        await pilot.pause()
        await type_on_keypad(pilot, "#correction_gain-value", "-3")
        await pilot.click("#apply")
        await settle(pilot)
        assert app.screen.status_text.startswith(f"{cfg}: control.feedforward.correction_gain: "
                                                 f"expected a number in (0, 10000], got -3")
    assert fake.commands == [] and cfg.read_text() == before


async def test_a_stepper_stops_at_the_schemas_bound(tmp_path):
    app, _fake, _cfg = ff_app(tmp_path)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("g")
        await pilot.pause()
        scr = app.screen
        scr.set_value("transport_delay_s", 0.0005)
        for _ in range(3):
            scr.step("transport_delay_s", -1)
        assert scr.values["transport_delay_s"] == 0.0              # ge=0: not below
        scr.set_value("filter_hz", 0.5)
        scr.step("filter_hz", -1)
        assert scr.values["filter_hz"] == 0.5                      # gt=0: 0 is refused


async def test_a_tracked_file_of_a_checkout_is_saved_only_on_confirmation(tmp_path):
    app, fake, cfg = ff_app(tmp_path)
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    subprocess.run(["git", "-C", str(tmp_path), "add", cfg.name], check=True)
    before = cfg.read_text()
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("g")
        await pilot.pause()
        scr = app.screen
        await pilot.click("#correction_gain-inc")
        await pilot.click("#apply")
        await settle(pilot)
        assert "applied; not saved" in scr.status_text and "tracked by git" in scr.status_text
        assert cfg.read_text() == before                          # live, not written
        assert fake.commands[-1] == Command(CommandKind.SET_FEEDFORWARD, {"correction_gain": 65.0})
        assert scr.query_one("#save-anyway").display
        await pilot.click("#save-anyway")
        await settle(pilot)
        assert scr.status_text == f"applied and saved to {cfg}"
    assert load_config(cfg).control.feedforward.correction_gain == 65.0


async def test_gains_of_the_pid_law_and_a_refusal(tmp_path):
    fake = FakeController(make_telemetry(State.HOLD, law="pid",
                                         law_params={"kp": 6.0, "ki": 4.0, "kd": 0.05}),
                          result=CommandResult(False, "in FAULT (camera lost)"))
    app = GimbalApp(fake)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("g")
        await pilot.pause()
        scr = app.screen
        assert [r.id for r in scr.query(".gain-row")] == ["row-kp", "row-ki", "row-kd"]
        await pilot.click("#kd-inc")
        await pilot.click("#apply")
        await settle(pilot)
        assert scr.status_text == "controller refused: in FAULT (camera lost)"
    assert fake.commands == [Command(CommandKind.SET_PID, {"kd": 0.06})]


@SIZES
async def test_jog_steps_each_joint_and_says_it_is_not_holding(size):
    fake = FakeController(make_telemetry(State.HOLD))
    app = GimbalApp(fake)
    async with app.run_test(size=size) as pilot:
        await pilot.press("j")
        await pilot.pause()
        scr = app.screen
        assert isinstance(scr, JogScreen) and min_button_rows(scr) >= 3
        assert "holding; a jog releases the lock" in str(scr.query_one("#jog-banner").render())
        for sel in ("#jog-0-p5", "#jog-1-m1", "#jog-2-p1"):
            assert await pilot.click(sel)
            await settle(pilot)
        banner = scr.query_one("#jog-banner")
        assert "NOT HOLDING (jogging)" in str(banner.render()) and banner.has_class("-not-holding")
        assert "-7.3°" in str(scr.query_one("#jog-angle-0").render())    # -12.3 + 5
        await pilot.click("#jog-hold")
        await settle(pilot)
    assert fake.commands == [Command(CommandKind.JOG, {"joint": 0, "delta_deg": 5.0}),
                             Command(CommandKind.JOG, {"joint": 1, "delta_deg": -1.0}),
                             Command(CommandKind.JOG, {"joint": 2, "delta_deg": 1.0}),
                             Command(CommandKind.HOLD)]


@SIZES
async def test_keypad_edits_and_cancels(size):
    got = []
    app = GimbalApp(FakeController(make_telemetry(State.HOLD)))
    async with app.run_test(size=size) as pilot:
        await pilot.pause()
        app.push_screen(KeypadScreen("x", "12"), got.append)
        await pilot.pause()
        assert min_button_rows(app.screen) >= 3
        for key in ("back", "dot", "5", "minus"):
            await pilot.click(f"#key-{key}")
            await pilot.pause(0.1)
        await pilot.press("7")
        await pilot.click("#key-ok")
        await pilot.pause()
        app.push_screen(KeypadScreen("x", "1"), got.append)
        await pilot.pause()
        await pilot.click("#key-cancel")
        await pilot.pause()
    assert got == ["1.5-7", None]
