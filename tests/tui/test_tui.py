"""Pilot tests of the UI at the touchscreen's 60x20: buttons and keys send the right commands,
the screen follows the controller, the gains screen validates with the schema and saves
atomically; plus the out-of-process path (socket client) and the `tui` subcommand."""

from __future__ import annotations

import argparse
import asyncio
import threading
from pathlib import Path

import pytest
import yaml

from fake_controller import FakeController, make_telemetry
from gimbal_vbac.config import TelemetryConfig, load_config
from gimbal_vbac.service.socket_client import ControlClient
from gimbal_vbac.service.socket_server import ControlServer
from gimbal_vbac.telemetry import Command, CommandKind, CommandResult, State
from gimbal_vbac.tui import LoopBridge, add_cli
from gimbal_vbac.tui.app import GimbalApp
from gimbal_vbac.tui.config_edit import edit_gains_text, yaml_scalar
from gimbal_vbac.tui.gains import GainsScreen as SettingsScreen
from gimbal_vbac.tui.screens import ConfirmStopScreen, LogScreen

REPO = Path(__file__).resolve().parents[2]
SIZE = (60, 20)


def status_text(app: GimbalApp) -> str:
    return str(app.main_screen.status.render())


async def settle(pilot, rounds: int = 30) -> None:
    """Let workers (and the workers they start) finish, then let the screen update."""
    app = pilot.app
    for _ in range(rounds):
        await app.workers.wait_for_complete()
        await pilot.pause()
        if not any(w.is_running for w in app.workers):
            break


@pytest.mark.parametrize("start, selector, kind, shown", [
    (State.IDLE, "#hold", CommandKind.HOLD, State.HOLD),
    (State.HOLD, "#hold", CommandKind.RELEASE, State.IDLE),
    (State.RECOVER, "#hold", CommandKind.RELEASE, State.IDLE),
    (State.HOLD, "#reacquire", CommandKind.REACQUIRE, State.ACQUIRE),
    (State.HOLD, "#home", CommandKind.HOME, State.HOME),
])
async def test_buttons_send_commands_and_show_the_new_state(start, selector, kind, shown):
    fake = FakeController(make_telemetry(start))
    app = GimbalApp(fake)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        assert f" {start.value} " in status_text(app)
        assert await pilot.click(selector)
        await settle(pilot)
        assert fake.commands == [Command(kind)]
        assert f" {shown.value} " in status_text(app)
        assert str(app.main_screen.hold_button.label) == \
            ("Release" if shown in (State.HOLD, State.ACQUIRE, State.RECOVER) else "Hold")
        assert kind.value in str(app.main_screen.query_one("#notice").render())


@pytest.mark.parametrize("start, key, kind, shown", [
    (State.IDLE, "h", CommandKind.HOLD, State.HOLD),
    (State.HOLD, "h", CommandKind.RELEASE, State.IDLE),
    (State.HOLD, "r", CommandKind.REACQUIRE, State.ACQUIRE),
    (State.IDLE, "o", CommandKind.HOME, State.HOME),
])
async def test_keys_send_commands_and_show_the_new_state(start, key, kind, shown):
    fake = FakeController(make_telemetry(start))
    app = GimbalApp(fake)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()                  # the first snapshot is on screen
        await pilot.press(key)
        await settle(pilot)
        assert fake.commands == [Command(kind)]
        assert f" {shown.value} " in status_text(app)


async def test_servo_key_toggles_enable_disable():
    fake = FakeController(make_telemetry(State.HOLD))      # servos on
    app = GimbalApp(fake)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        await pilot.press("e")
        await settle(pilot)
        assert "servos OFF" in str(app.main_screen.query_one("#link").render())
        await pilot.press("e")
        await settle(pilot)
    assert [c.kind for c in fake.commands] == [CommandKind.DISABLE, CommandKind.ENABLE]


@pytest.mark.parametrize("how", ["button", "key"])
async def test_stop_asks_first(how):
    fake = FakeController(make_telemetry(State.HOLD))
    app = GimbalApp(fake)
    async with app.run_test(size=SIZE) as pilot:
        for answer, sent in (("no", []), ("yes", [Command(CommandKind.STOP)])):
            if how == "button":
                await pilot.click("#stop")
            else:
                await pilot.press("s")
            await pilot.pause()
            assert isinstance(app.screen, ConfirmStopScreen)
            assert fake.commands == []
            if how == "button":
                await pilot.click(f"#confirm-{answer}")
            else:
                await pilot.press("y" if answer == "yes" else "escape")
            await settle(pilot)
            assert not isinstance(app.screen, ConfirmStopScreen)
            assert fake.commands == sent


async def test_refused_command_is_shown():
    fake = FakeController(make_telemetry(State.IDLE), result=CommandResult(False, "no features"))
    app = GimbalApp(fake)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        await pilot.press("h")
        await settle(pilot)
        assert "hold: refused (no features)" in str(app.main_screen.query_one("#notice").render())
        assert " IDLE " in status_text(app)


async def test_screen_follows_the_controller_without_input():
    fake = FakeController(make_telemetry(State.HOLD))
    app = GimbalApp(fake, refresh_hz=50)                   # capped at 10 Hz
    assert app.refresh_hz == 10
    async with app.run_test(size=SIZE) as pilot:
        fake.snap = make_telemetry(State.FAULT, frame_index=600)
        await pilot.pause(0.3)
        assert " FAULT " in status_text(app)
        assert "○ down" in str(app.main_screen.query_one("#link").render())


async def test_plot_key_switches_preview_and_plot_on_the_small_screen():
    app = GimbalApp(FakeController(make_telemetry(State.HOLD)))
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        preview, plot = app.main_screen.query_one("#preview"), app.main_screen.query_one("#plot")
        assert preview.display and not plot.display
        await pilot.press("p")
        await pilot.pause()
        assert plot.display and not preview.display
    app = GimbalApp(FakeController(make_telemetry(State.HOLD)))
    async with app.run_test(size=(100, 30)) as pilot:   # both on a larger screen
        await pilot.pause()
        assert app.main_screen.query_one("#preview").display
        assert app.main_screen.query_one("#plot").display


async def test_log_screen_lists_states_and_commands():
    fake = FakeController(make_telemetry(State.IDLE))
    app = GimbalApp(fake)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        await pilot.press("h")
        await settle(pilot)
        await pilot.press("l")
        await pilot.pause()
        assert isinstance(app.screen, LogScreen)
        text = "\n".join(str(line.text) for line in app.screen.log_view.lines)
        assert "state IDLE" in text and "> hold" in text and "< hold: ok" in text
        assert "state IDLE -> HOLD" in text
        await pilot.press("escape")
        assert app.screen is app.main_screen


async def test_disconnected_controller_is_obvious():
    class Gone(FakeController):
        connected = False
    app = GimbalApp(Gone(make_telemetry(State.HOLD)))
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        assert "NO CONTROLLER" in status_text(app)


# -- gains -------------------------------------------------------------------------------------

CONFIG_TEXT = """\
# test rig config
calibration:
  file: {calib}   # the simulated camera

control:
  law: proportional      # keep me
  gain: {{lambda0: 6.0, lambda_inf: 3.0, slope: 40.0}}   # tuned 2026-05
  depth_m: 2.0

sim:
  profile: still   # no motion
"""


@pytest.fixture
def config_file(tmp_path) -> Path:
    p = tmp_path / "rig.yaml"
    p.write_text(CONFIG_TEXT.format(calib=REPO / "calib" / "sim_640x480.yaml"))
    p.chmod(0o640)
    return p


async def open_settings(pilot, values) -> SettingsScreen:
    """Open the Gains screen and type each value on its keypad (tap the value, the keys, OK)."""
    await pilot.press("g")
    await pilot.pause()
    screen = pilot.app.screen
    assert isinstance(screen, SettingsScreen)
    for key, text in values.items():
        await type_on_keypad(pilot, f"#{key}-value", text)
        assert pilot.app.screen is screen
    return screen


async def type_on_keypad(pilot, selector: str, text: str) -> None:
    from gimbal_vbac.tui.keypad import KeypadScreen
    assert await pilot.click(selector)
    await pilot.pause()
    assert isinstance(pilot.app.screen, KeypadScreen)
    assert await pilot.click("#key-clear")
    names = {"-": "minus", ".": "dot", "_": "under"}
    for ch in text:
        await pilot.click(f"#key-{names.get(ch, ch)}")
        await pilot.pause(0.1)                        # a finger's pace (a repeated key)
    assert pilot.app.screen.text == text
    assert await pilot.click("#key-ok")
    await pilot.pause()


@pytest.mark.parametrize("values, message", [
    ({"lambda0": "-1"}, "control.gain.lambda0: expected a number in (0, 1000], got -1"),
    ({"lambda0": "1.2.3"}, "control.gain.lambda0: expected a number in (0, 1000], got '1.2.3'"),
    ({"slope": "-0.5"}, "control.gain.slope: expected a number in [0, 1e+06], got -0.5"),
    ({"lambda0": "2", "lambda_inf": "5"}, "control.gain.lambda_inf: expected a value <= lambda0 = 2, got 5"),
])
@pytest.mark.parametrize("with_file", [True, False])
async def test_settings_reject_bad_gains_with_the_schema_message(config_file, values, message,
                                                                 with_file):
    before = config_file.read_text()
    fake = FakeController(make_telemetry(State.HOLD))
    app = GimbalApp(fake, config_path=config_file if with_file else None)
    async with app.run_test(size=SIZE) as pilot:
        screen = await open_settings(pilot, values)
        await pilot.click("#apply")
        await settle(pilot)
        assert message in screen.status_text
        if with_file:
            assert screen.status_text.startswith(f"{config_file}: ")
    assert fake.commands == []
    assert config_file.read_text() == before


async def test_settings_apply_sends_and_saves_atomically(config_file):
    before = config_file.read_text()
    fake = FakeController(make_telemetry(State.HOLD))
    app = GimbalApp(fake, config_path=config_file)
    async with app.run_test(size=SIZE) as pilot:
        screen = await open_settings(pilot, {"lambda0": "7.5", "lambda_inf": "2.5", "slope": "30"})
        assert str(screen.query_one("#slope-value").label) == "30"
        await pilot.press("ctrl+s")
        await settle(pilot)
        assert screen.status_text == f"applied and saved to {config_file}"
        await pilot.press("escape")
        await pilot.pause()
        assert " HOLD " in status_text(app)
    assert fake.commands == [Command(CommandKind.SET_GAINS,
                                     {"lambda0": 7.5, "lambda_inf": 2.5, "slope": 30.0})]
    assert fake.snap.gains == (7.5, 2.5, 30.0)
    after = config_file.read_text()
    old_lines, new_lines = before.splitlines(), after.splitlines()
    changed = [(a, b) for a, b in zip(old_lines, new_lines) if a != b]
    assert len(old_lines) == len(new_lines)
    assert changed == [("  gain: {lambda0: 6.0, lambda_inf: 3.0, slope: 40.0}   # tuned 2026-05",
                        "  gain: {lambda0: 7.5, lambda_inf: 2.5, slope: 30.0}   # tuned 2026-05")]
    cfg = load_config(config_file)
    assert (cfg.control.gain.lambda0, cfg.control.gain.lambda_inf, cfg.control.gain.slope) == \
        (7.5, 2.5, 30)
    assert (config_file.stat().st_mode & 0o777) == 0o640      # permissions kept
    assert sorted(p.name for p in config_file.parent.iterdir()) == ["rig.yaml"]  # no temp left


async def test_settings_do_not_save_what_the_controller_refused(config_file):
    before = config_file.read_text()
    fake = FakeController(make_telemetry(State.HOLD), result=CommandResult(False, "busy"))
    app = GimbalApp(fake, config_path=config_file)
    async with app.run_test(size=SIZE) as pilot:
        screen = await open_settings(pilot, {"lambda0": "8"})
        await pilot.click("#apply")
        await settle(pilot)
        assert screen.status_text == "controller refused: busy"
    assert config_file.read_text() == before


async def test_settings_without_a_config_file_apply_only():
    fake = FakeController(make_telemetry(State.HOLD))
    app = GimbalApp(fake)
    async with app.run_test(size=SIZE) as pilot:
        screen = await open_settings(pilot, {"lambda0": "9"})
        assert "not saved" in str(screen.query_one("#settings-file").render())
        await pilot.click("#apply")
        await settle(pilot)
        assert screen.status_text == "applied (no config file: not saved)"
    assert fake.commands[0].args == {"lambda0": 9.0, "lambda_inf": 3.0, "slope": 40.0}


@pytest.mark.parametrize("text", [
    "control:\n  gain:\n    lambda0: 6.0   # a\n    slope: 40  # b\n  depth_m: 2\n",
    "control:\n  law: mean\n",
    "control: {law: mean}\n",
    "camera: {fps: 30}\n",
    "control:\n  gain: {}\n",
])
def test_gain_edit_keeps_the_rest_of_the_file(text):
    gains = {"lambda0": 7.0, "lambda_inf": 1e-05, "slope": 30}
    out = edit_gains_text(text, gains)
    data, before = yaml.safe_load(out), yaml.safe_load(text)
    assert data["control"]["gain"] == gains
    ctl = before.get("control", {})
    assert {k: v for k, v in data["control"].items() if k != "gain"} == \
        {k: v for k, v in ctl.items() if k != "gain"}
    assert {k: v for k, v in data.items() if k != "control"} == \
        {k: v for k, v in before.items() if k != "control"}
    for comment in ("# a", "# b"):
        assert (comment in out) == (comment in text)


def test_yaml_scalars_read_back_exactly():
    for v in (6.0, 0.1, 1e-05, 1e20, 3, 123456.789):
        assert yaml.safe_load(yaml_scalar(v)) == v


# -- out of process and in-process runners -----------------------------------------------------

async def test_app_over_the_socket(tmp_path):
    fake = FakeController(make_telemetry(State.IDLE))
    async with ControlServer(fake, TelemetryConfig(socket_path=str(tmp_path / "c.sock"))) as srv:
        client = await ControlClient.connect(srv.path)
        await client.subscribe(10, preview=True)
        app = GimbalApp(client)
        async with app.run_test(size=SIZE) as pilot:
            await pilot.pause(0.3)
            assert " IDLE " in status_text(app)
            await pilot.press("h")
            await settle(pilot)
            await pilot.pause(0.3)                  # the next telemetry line shows the change
            assert fake.commands == [Command(CommandKind.HOLD)]
            assert " HOLD " in status_text(app)
            await srv.close()
            await pilot.pause(0.3)
            assert "NO CONTROLLER" in status_text(app)
        await client.close()


async def test_loop_bridge_runs_commands_in_the_controller_loop():
    fake = FakeController(make_telemetry(State.IDLE))
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    seen = []
    orig = fake.command

    async def command(cmd):
        seen.append(asyncio.get_running_loop())
        return await orig(cmd)
    fake.command = command
    try:
        app = GimbalApp(LoopBridge(fake, loop))
        async with app.run_test(size=SIZE) as pilot:
            await pilot.press("h")
            await settle(pilot)
            assert " HOLD " in status_text(app)
        assert seen == [loop]
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(2)
        loop.close()


def test_tui_subcommand_without_a_controller_exits_1(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="gimbal-vbac")
    add_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["tui", "--socket", str(tmp_path / "none.sock")])
    assert args.func(args) == 1
    err = capsys.readouterr().err
    assert "no controller running" in err and str(tmp_path / "none.sock") in err


def test_tui_subcommand_bad_config_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("control: {gian: 1}\n")
    parser = argparse.ArgumentParser(prog="gimbal-vbac")
    add_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["tui", "--config", str(bad)])
    assert args.func(args) == 2
    assert "did you mean 'gain'?" in capsys.readouterr().err


# ------------------------------------------------------------------------------ control modes


@pytest.mark.parametrize("how", ["key", "button"])
async def test_mode_selector_cycles_the_modes(how):
    fake = FakeController(make_telemetry(State.HOLD))
    app = GimbalApp(fake)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        for _ in range(5):
            if how == "key":
                await pilot.press("m")
            else:
                assert await pilot.click("#mode")
                await pilot.pause(0.25)      # past the button's press animation
            await settle(pilot)
        assert [c.args["mode"] for c in fake.commands] == ["centre", "slew", "dct", "follow",
                                                           "hold"]
        assert all(c.kind is CommandKind.SET_MODE for c in fake.commands)
        assert "mode hold" in str(app.main_screen.query_one("#mode-info").render())


async def test_tap_on_the_preview_selects_a_target_box_in_centre_mode():
    from gimbal_vbac.tui.widgets import PreviewView
    fake = FakeController(make_telemetry(State.HOLD))
    app = GimbalApp(fake)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        prev = app.main_screen.query_one(PreviewView)
        w, h = prev.size.width, prev.size.height
        assert await pilot.click("#preview", offset=(w // 2, h // 2))   # hold mode: a hint
        await settle(pilot)
        assert fake.commands == [] and "centre mode first" in app.main_screen.notice
        await pilot.press("m")                          # -> centre
        await settle(pilot)
        # the cell nearest the picture's centre (a cell is 2 picture rows: ~23 px here)
        row = min(range(h), key=lambda r: abs((prev.cell_to_image_px(w // 2, r) or (0, 1e9))[1] - 120))
        p = prev.cell_to_image_px(w // 2, row)
        assert p is not None and abs(p[0] - 160) < 8 and abs(p[1] - 120) < 12
        assert await pilot.click("#preview", offset=(w // 2, row))
        await settle(pilot)
        cmd = fake.commands[-1]
        assert cmd.kind is CommandKind.SELECT_TARGET
        x0, y0, x1, y1 = cmd.args["rect_px"]              # capture px (640x480), 80 px box
        assert x1 - x0 == pytest.approx(80) and y1 - y0 == pytest.approx(80)
        assert abs((x0 + x1) / 2 - 320) < 16 and abs((y0 + y1) / 2 - 240) < 24
        assert fake.snap.target_box is not None
        assert "mode centre tracking" in str(app.main_screen.query_one("#mode-info").render())
        await pilot.press("t")                          # the whole cluster
        await settle(pilot)
        assert fake.commands[-1] == Command(CommandKind.SELECT_TARGET)


def test_target_box_is_drawn_on_the_preview():
    from gimbal_vbac.tui.widgets import TARGET_RGB, render_preview_rgb
    t = make_telemetry(State.HOLD, mode="centre", target_box=(100.0, 80.0, 220.0, 160.0),
                       points_px=None, desired_px=None)
    rgb = render_preview_rgb(t, 80, 60)                 # 4x smaller than 320x240
    assert (rgb[20, 25:55] == TARGET_RGB).all() and (rgb[20:40, 25] == TARGET_RGB).all()
    assert not (rgb[30, 40] == TARGET_RGB).all()


def test_mode_text_shows_slew_progress_failure_and_dct_iterations():
    from gimbal_vbac.tui.widgets import mode_text
    assert mode_text(make_telemetry()) == ""
    t = make_telemetry(mode="slew", mode_phase="track", slew_progress=0.625, slew_planned_s=1.387)
    assert mode_text(t) == "mode slew track 62% plan 1.39 s"
    t = make_telemetry(mode="slew", mode_phase="failed", mode_reason="saved view 'door' not found")
    assert mode_text(t).endswith("failed — saved view 'door' not found")
    t = make_telemetry(mode="dct", mode_phase="converged", dct_iterations=27, dct_converged=True)
    assert mode_text(t) == "mode dct converged 27 it ✓"


async def test_views_screen_saves_goes_to_and_deletes():
    from gimbal_vbac.tui.screens import ViewsScreen
    fake = FakeController(make_telemetry(State.HOLD, views=("door",)))
    app = GimbalApp(fake)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        await pilot.press("v")
        await settle(pilot)
        scr = app.screen
        assert isinstance(scr, ViewsScreen)
        assert fake.commands[-1] == Command(CommandKind.LIST_VIEWS)
        assert scr.names == ["door"] and scr.selected() == "door"
        assert scr.name == "view-1"                      # proposed without a keyboard
        # a bad name (typed on the keypad) never reaches the controller
        await type_on_keypad(pilot, "#view-name", "-1")
        assert scr.name == "-1"
        assert await pilot.click("#view-save")
        await settle(pilot)
        assert "name: expected 1 to 32 characters" in scr.status_text
        assert fake.commands[-1].kind is CommandKind.LIST_VIEWS
        await type_on_keypad(pilot, "#view-name", "7_2")
        assert await pilot.click("#view-save")
        await settle(pilot)
        await pilot.pause(0.25)
        assert fake.commands[-1] == Command(CommandKind.SAVE_VIEW, {"name": "7_2"})
        assert scr.names == ["7_2", "door"]
        assert scr.name == "view-1"                      # the next proposal
        assert await pilot.click("#view-save")          # saved as proposed
        await settle(pilot)
        await pilot.pause(0.25)
        assert fake.commands[-1] == Command(CommandKind.SAVE_VIEW, {"name": "view-1"})
        assert scr.name == "view-2"
        items = {str(b.label): b for b in scr.query(".view-item")}
        assert set(items) == {"door", "view-1", "7_2"}
        assert await pilot.click(items["door"])
        await pilot.pause()
        assert await pilot.click("#view-delete")
        await settle(pilot)
        await pilot.pause(0.25)
        assert fake.commands[-1] == Command(CommandKind.DELETE_VIEW, {"name": "door"})
        assert scr.names == ["7_2", "view-1"]
        items = {str(b.label): b for b in scr.query(".view-item")}
        assert await pilot.click(items["7_2"])
        await pilot.pause()
        assert scr.selected() == "7_2"
        assert await pilot.click("#view-goto")
        await settle(pilot)
        await pilot.pause(0.25)
        assert fake.commands[-1] == Command(CommandKind.GOTO_VIEW, {"name": "7_2"})
        assert not isinstance(app.screen, ViewsScreen)     # back to watch the slew
        assert "mode slew point 0%" in str(app.main_screen.query_one("#mode-info").render())


async def test_a_fault_before_the_first_frame_is_shown_not_waited_for():
    """`run` with the camera unplugged at start: FAULT, no frame ever; the UI says FAULT."""
    fake = FakeController(make_telemetry(State.FAULT, frame_index=-1,
                                         message="camera: cannot open /dev/gimbal-camera"))
    app = GimbalApp(fake)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        assert " FAULT " in status_text(app) and "WAIT" not in status_text(app)
        assert any("state FAULT" in line for line in app.events)


async def test_log_screen_shows_where_the_controller_logs_and_follows_that_file(tmp_path):
    log = tmp_path / "controller.log"
    log.write_text("2026-01-01 10:00:00.000 INFO    gimbal_vbac.x: old line\n")
    app = GimbalApp(FakeController(make_telemetry(State.HOLD)), log_where=str(log))
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("l")
        await pilot.pause()
        scr = app.screen
        assert str(scr.query_one("#log-where").render()) == f"controller log: {log}"
        with log.open("a") as f:
            f.write("2026-01-01 10:00:01.000 WARNING gimbal_vbac.y: new line\n")
        await pilot.pause(1.3)
        text = "\n".join(str(line.text) for line in scr.log_view.lines)
        assert "log  2026-01-01 10:00:00.000 INFO    gimbal_vbac.x: old line" in text
        assert text.count("new line") == 1
