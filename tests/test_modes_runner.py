"""ModeRunner against a minimal ModeHost: the modes' lifecycle without the whole controller."""

from __future__ import annotations

import numpy as np
import pytest

from gimbal_vbac.camera_model import load_calibration
from gimbal_vbac.clock import VirtualClock
from gimbal_vbac.config import SIM_CONFIG, load_config, replace_in
from gimbal_vbac.control import ControlCore
from gimbal_vbac.modes.runner import ModeRunner
from gimbal_vbac.telemetry import CommandKind, State
from gimbal_vbac.vision import FeatureTracker


class Host:
    """The ModeHost side of a controller, and nothing else."""

    def __init__(self, cfg, camera):
        self.cfg = cfg
        self.core = ControlCore(cfg)
        self.tracker = FeatureTracker.from_config(cfg, camera)
        self.clock = VirtualClock()
        self.state = State.IDLE
        self.link_ready = True
        self.last_image = None
        self.states: list[tuple[State, str]] = []
        self.locks = 0

    def set_state(self, state, why):
        self.state = state
        self.states.append((state, why))

    def count_lock(self):
        self.locks += 1


@pytest.fixture
def runner(tmp_path):
    cfg = replace_in(load_config(SIM_CONFIG), "modes.views.directory", str(tmp_path / "views"))
    camera = load_calibration(cfg.calibration.file)
    host = Host(cfg, camera)
    return ModeRunner(host, camera), host


def test_mode_switches_hand_the_setpoint_over_and_log(runner):
    modes, host = runner
    assert modes.mode == "hold" and modes.controller() is None
    host.state = State.HOLD
    msg = modes.set_mode("centre")
    assert msg.startswith("mode centre; no target yet (no tracked features yet)")
    assert modes.controller("centre") is modes.controller()          # cached
    # a hold request in DCT mode waits for the next frame as the reference
    assert modes.set_mode("dct") == "mode dct" and modes.dct_pending
    assert modes.hold_requested().message == "DCT: the next frame is the reference"
    # release / home / reacquire end it; the core takes the setpoint back from the mode
    modes.controller("dct").q_cmd = host.core.q_cmd + 0.01
    modes.stop(CommandKind.RELEASE.value)
    assert not modes.dct_pending and not modes.dct_active
    np.testing.assert_allclose(host.core.q_cmd, modes.controller("dct").q_cmd)
    assert [e for _, e, _ in modes.log] == ["mode", "mode"]
    with pytest.raises(ValueError, match="mode: expected one of hold, centre, slew, dct"):
        modes.set_mode("center")


def test_view_commands_and_telemetry(runner):
    modes, host = runner
    res = modes.command(CommandKind.SAVE_VIEW, {"name": "a"}, None)
    assert not res.ok and res.message == "save_view: no frame yet"
    res = modes.command(CommandKind.GOTO_VIEW, {"name": "nowhere"}, None)
    assert not res.ok and res.message.startswith("goto_view: ")
    assert modes.command(CommandKind.LIST_VIEWS, {}, None).message == "0 views"
    assert modes.command(CommandKind.HOLD, {}, None) is None            # not a mode command
    t = modes.telemetry(0.0, (640, 480), lambda p: p / 2)
    assert t["mode"] == "hold" and t["views"] == () and t["capture_size"] == (640, 480)
