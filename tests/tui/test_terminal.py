"""The terminal belongs to the UI (issue 18, item 4): the controller logs elsewhere, the UI
draws "starting…" before the controller is up, then goes live. Times are measured by
tools/bench_ui_start.py (no timing assertions here: order and content)."""

from __future__ import annotations

import asyncio
import io
import sys
from pathlib import Path

import pytest

from fake_controller import FakeController, make_telemetry
from gimbal_vbac.config import SIM_CONFIG, TelemetryConfig, load_config
from gimbal_vbac.service.socket_server import ControlServer
from gimbal_vbac.telemetry import Command, CommandKind, State
from gimbal_vbac.tui import _NotYet, attach
from gimbal_vbac.tui.app import GimbalApp
from gimbal_vbac.tui.launch import default_log_file, log_while_ui_owns_terminal

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))
import bench_ui_start  # noqa: E402


@pytest.fixture(autouse=True)
def restore_logging():
    import logging
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
            h.close()
    for h in handlers:
        if h not in root.handlers:
            root.addHandler(h)
    root.setLevel(level)


class TtyStream(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_log_goes_to_a_file_while_the_ui_owns_the_terminal(tmp_path):
    import logging
    cfg = load_config(SIM_CONFIG)
    tty = TtyStream()
    where = log_while_ui_owns_terminal(cfg, "INFO", stderr=tty,
                                       environ={"XDG_STATE_HOME": str(tmp_path)})
    assert where == str(tmp_path / "gimbal-vbac" / "controller.log")
    logging.getLogger("gimbal_vbac.test").info("a line for the file")
    for h in logging.getLogger().handlers:
        h.flush()
    assert tty.getvalue() == ""                                  # nothing on the terminal
    assert "a line for the file" in Path(where).read_text()
    assert default_log_file({"XDG_STATE_HOME": "/x"}) == Path("/x/gimbal-vbac/controller.log")


def test_a_redirected_stderr_keeps_the_log(tmp_path):
    cfg = load_config(SIM_CONFIG)
    f = open(tmp_path / "err.txt", "w")
    try:
        assert log_while_ui_owns_terminal(cfg, "INFO", stderr=f) == str(tmp_path / "err.txt")
    finally:
        f.close()


async def test_starting_is_drawn_before_the_controller_then_the_live_screen():
    app = GimbalApp(_NotYet("/run/x.sock"), starting="waiting for the controller at /run/x.sock")
    async with app.run_test(size=(60, 20)) as pilot:
        await pilot.pause()
        text = str(app.main_screen.status.render())
        assert "STARTING" in text and "starting… waiting for the controller" in text
        res = await app.execute(Command(CommandKind.HOLD))
        assert not res.ok and "not up yet" in res.message
        fake = FakeController(make_telemetry(State.HOLD))
        app.set_handle(fake, "/etc/gimbal-vbac/config.yaml")
        await pilot.pause()
        assert " HOLD " in str(app.main_screen.status.render())
        assert app.config_path == "/etc/gimbal-vbac/config.yaml"


async def test_attach_with_wait_draws_first_and_attaches_when_the_socket_appears(tmp_path):
    sock = tmp_path / "c.sock"
    fake = FakeController(make_telemetry(State.HOLD))
    seen: dict = {}

    def on_app(app):
        seen["app"] = app

    ui = asyncio.get_running_loop().create_task(
        attach(sock, wait_s=20, headless=True, on_app=on_app))
    for _ in range(100):
        await asyncio.sleep(0.05)
        if "app" in seen and seen["app"].is_running:
            break
    app = seen["app"]
    await asyncio.sleep(0.3)
    assert app.starting and "STARTING" in str(app.main_screen.status.render())
    cfg_file = tmp_path / "rig.yaml"
    async with ControlServer(fake, TelemetryConfig(socket_path=str(sock)),
                             config_path=cfg_file) as srv:
        for _ in range(100):
            await asyncio.sleep(0.05)
            if not app.starting and " HOLD " in str(app.main_screen.status.render()):
                break
        assert not app.starting and " HOLD " in str(app.main_screen.status.render())
        assert app.config_path == str(cfg_file)           # where the controller's config is
        assert srv.n_clients == 1
        app.exit()
        assert await asyncio.wait_for(ui, 10) == 0


@pytest.mark.parametrize("redirect", [False, True], ids=["terminal", "2>file"])
def test_sim_realtime_tui_draws_starting_then_live_and_no_log_on_the_terminal(tmp_path, redirect):
    err = tmp_path / "err.txt" if redirect else None
    res = bench_ui_start.run(4.0, stderr_to=str(err) if err else None,
                             state_home=str(tmp_path / "state"), timeout_s=120)
    assert res["exit_status"] == 0, res["output"][-2000:]
    assert res["saw_starting"] and res["first_frame_s"] is not None
    assert res["live_s"] is not None and res["first_frame_s"] <= res["live_s"]
    assert res["textual_s"] is not None and res["first_frame_s"] <= res["textual_s"]
    assert res["log_lines"] == 0                 # the controller wrote nothing over the UI
    log = err if redirect else tmp_path / "state" / "gimbal-vbac" / "controller.log"
    text = log.read_text()
    assert "gimbal_vbac.service.controller: IDLE -> ACQUIRE" in text
    assert b"simulated 4" in res["output"]       # the summary after the UI has gone
