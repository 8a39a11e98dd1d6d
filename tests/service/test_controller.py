"""The controller's state machine: start-up without a camera, and each transition (IDLE ->
ACQUIRE -> HOLD -> RECOVER -> HOLD, into and out of FAULT, HOME) asserted by the state
sequence (Controller.state_log) and by the setpoints sent.

The transition tests run the unchanged Controller in the closed-loop simulator on the virtual
clock (the real SerialLink over a pty to the simulated firmware, the rendered camera, the servo
physics): deterministic, about two seconds of wall time each. The setpoints are observed at
both ends: every SerialLink.send_joint_targets call (with the controller's state at the call)
and every SET_TARGETS the simulated firmware decodes.
"""

import asyncio
import dataclasses
import math

import numpy as np
import pytest

from gimbal_vbac.camera.model import load_calibration
from gimbal_vbac.clock import MonotonicClock, VirtualClock
from gimbal_vbac.config import SIM_CONFIG, load_config, replace_in
from gimbal_vbac.camera.frames import Frame, SourceError, SourceStats
from gimbal_vbac.service.controller import (HOME_DONE_RAD, HOME_SPEED_RAD_S, Controller)
from gimbal_vbac.sim.harness import FaultPlan
from gimbal_vbac.telemetry import CommandKind

from controller_helpers import (DRIFT_DEG_S, DRIFT_START_S, FPS, PROCESSING_S, Q_HOME, command,  # noqa: F401
                                entered, frames_in_state, run_sim, states_of)


class SteppingClock(VirtualClock):
    """Virtual time for a controller without a link: nobody else waits on the clock, so a
    sleep moves it forward itself (deterministic, whatever the machine's load)."""

    async def sleep(self, seconds: float) -> None:
        self.set(self.now() + max(0.0, seconds))
        await asyncio.sleep(0)


class LateCamera:
    """A camera that is missing for the first ``fail`` start() calls, then delivers a
    textured frame every 1/45 s of the virtual ``clock``."""

    def __init__(self, fail: int, clock: VirtualClock):
        self.fail = fail
        self.clock = clock
        self.starts = 0
        self.stats = SourceStats()
        self.size = (640, 480)
        rng = np.random.default_rng(0)
        img = rng.integers(0, 255, (60, 80), dtype=np.uint8)
        self.image = np.kron(img, np.ones((8, 8), np.uint8))
        self.index = 0

    def start(self):
        self.starts += 1
        if self.starts <= self.fail:
            raise SourceError("camera.device: cannot open V4L2 device '/dev/video9': gone")

    async def aread(self, timeout_s=None):
        self.clock.set(self.clock.now() + 1 / 45)
        await asyncio.sleep(0)
        self.index += 1
        # sensor noise: a live camera never delivers the same image twice (the controller
        # takes a repeated image for a frozen camera)
        noise = np.random.default_rng(self.index).integers(0, 2, self.image.shape, dtype=np.uint8)
        return Frame(self.image + noise, self.clock.now(), self.index)

    def stop(self):
        pass


def test_missing_camera_at_start_is_a_fault_that_recovers():
    cfg = load_config(SIM_CONFIG)
    cfg = replace_in(cfg, "camera.reopen_backoff_min_s", 0.05)
    cfg = replace_in(cfg, "camera.reopen_backoff_max_s", 0.1)
    clock = SteppingClock()
    cam = LateCamera(fail=2, clock=clock)
    ctl = Controller(cfg, cam, None, clock, camera=load_calibration(cfg.calibration.file))
    stats = asyncio.run(ctl.run(duration_s=1.0))
    states = [s for _, s, _ in ctl.state_log]
    assert cam.starts == 3
    # FAULT while the device is missing, then the normal start once it opens (no restart)
    assert states == ["FAULT", "ACQUIRE", "HOLD"]
    assert stats.camera_faults == 1 and stats.faults == 1 and stats.frames > 10


# ---------------------------------------------------------------------------------------------
# The transitions, in the closed-loop simulator
# ---------------------------------------------------------------------------------------------

def test_idle_acquire_hold_recover_hold(drift_csv):
    """IDLE (auto_lock off) -> ACQUIRE on the operator's command -> HOLD on the next frame ->
    RECOVER while the tracker reports too few inliers -> HOLD when it reports enough again.

    The tracker as it is does not come back from a real loss by itself (a feature lost is
    dropped, and below tracker.min_features no new ones are detected), so the loss is put into
    its verdict: for the frames in ``loss`` its result says ``lost`` while its features go on being
    tracked. A controller that ignored the verdict would go on moving the setpoints with them.
    """
    t_cmd, loss = 0.6, (1.0, 1.3)

    def lose_frames(controller):
        update = controller.tracker.update

        def update_with_loss(frame):
            res = update(frame)
            if loss[0] <= frame.t_capture_s < loss[1]:
                res = dataclasses.replace(res, lost=True, n_inliers=3)
            return res
        controller.tracker.update = update_with_loss

    r, spy = run_sim(1.6, motion=drift_csv, auto_lock=False, setup=lose_frames,
                     at=((t_cmd, command(CommandKind.REACQUIRE)),))
    ctl = r.controller
    assert [(s, why) for _, s, why in ctl.state_log] == [
        ("ACQUIRE", "re-acquire"), ("HOLD", "locked on 100 features"),
        ("RECOVER", "only 3 features"), ("HOLD", "re-locked on 100 features")]
    t_acquire, t_hold = entered(ctl, "ACQUIRE"), entered(ctl, "HOLD")
    t_recover, t_back = entered(ctl, "RECOVER"), entered(ctl, "HOLD", 1)
    # the command is applied before the next frame, which is locked on
    assert t_cmd <= t_acquire <= t_hold <= t_cmd + 1 / FPS + PROCESSING_S
    # (state_log stamps are the controller's clock: a frame's capture plus its processing)
    frame_s = 1 / FPS + PROCESSING_S
    assert loss[0] <= t_recover <= loss[0] + frame_s and loss[1] <= t_back <= loss[1] + frame_s
    # IDLE: the servos stay where the link found them (home), though the base turns
    idle = [(s, q) for t, s, q in spy.calls if t < t_hold]
    assert {s for s, _ in idle} == {"IDLE"} and len(idle) >= round((t_cmd - 0.2) * FPS)
    assert all(np.array_equal(q, Q_HOME) for _, q in idle)
    # HOLD: the setpoints follow the turning base (yaw against it)
    held = spy.last_before(t_recover)
    assert math.degrees(Q_HOME[0] - held[0]) > 0.5 * DRIFT_DEG_S * (t_recover - DRIFT_START_S)
    # RECOVER: the last HOLD setpoint, unchanged, every frame
    recovering = spy.sent_between(t_recover, t_back)
    assert len(recovering) == round((t_back - t_recover) * FPS)
    assert all(np.array_equal(q, held) for q in recovering)
    # back in HOLD: the law continues from the held setpoint (no jump: at most the base's turn
    # while it was held, one frame more), towards the turned view
    step = spy.first_from(t_back) - held
    assert 0 < -step[0] <= math.radians(DRIFT_DEG_S * (t_back - t_recover + 1 / FPS))
    assert np.abs(step[1:]).max() < math.radians(0.1)
    assert ctl.stats.reacquisitions == 1
    assert ctl.tracker.locks == 1 and ctl.tracker.relocks == 0      # the reference was kept


@pytest.mark.parametrize("what", ["camera", "serial"])
def test_fault_holds_no_setpoints_and_comes_back(drift_csv, what):
    """HOLD -> FAULT when the camera or the serial link goes for 0.5 s -> RECOVER -> HOLD when
    it is back; no setpoint is sent in FAULT (with the serial link gone the frames still come:
    the controller skips the send), and the setpoints go on from the last one, no jump."""
    gap = (1.5, 0.5)
    faults = FaultPlan(camera=(gap,)) if what == "camera" else FaultPlan(serial=(gap,))
    r, spy = run_sim(3.0, motion=drift_csv, faults=faults)
    ctl = r.controller
    assert states_of(ctl) == ["ACQUIRE", "HOLD", "FAULT", "RECOVER", "HOLD"]
    fault_why = [why for _, s, why in ctl.state_log if s == "FAULT"][0]
    assert fault_why.startswith(f"{what}: ")
    t_fault, t_resume = entered(ctl, "FAULT"), entered(ctl, "RECOVER")
    assert gap[0] <= t_fault <= gap[0] + 1 / FPS + PROCESSING_S
    assert gap[0] + gap[1] <= t_resume < gap[0] + gap[1] + 0.1
    assert entered(ctl, "HOLD", 1) == t_resume           # the reference still matches at once
    if what == "serial":
        # the camera went on: frames were processed in FAULT, none of them sent a setpoint
        assert frames_in_state(ctl, "FAULT") >= round(0.9 * (t_resume - t_fault) * FPS)
    else:
        assert frames_in_state(ctl, "FAULT") == 0           # no frames to process
    assert spy.sent_between(t_fault, t_resume) == []
    assert "FAULT" not in {s for _, s, _ in spy.calls}
    assert spy.received_between(t_fault, t_resume) == []
    # the firmware got the setpoints before and after
    assert len(spy.received_between(t_fault - 0.2, t_fault)) >= 8
    assert len(spy.received_between(t_resume, t_resume + 0.2)) >= 8
    # no jump: the first setpoint after the fault is at most the base's turn during it away
    # from the last one before (a restart from home, or from a released servo, would be
    # several degrees)
    before, after = spy.last_before(t_fault), spy.first_from(t_resume)
    step = after - before
    assert 0 < -step[0] <= math.radians(DRIFT_DEG_S * (t_resume - t_fault + 2 / FPS))
    assert np.abs(step[1:]).max() < math.radians(0.1)
    key = "camera_faults" if what == "camera" else "link_faults"
    assert r.report[key] == 1 and r.report["faults"] == 1


def test_home_command_slews_at_home_speed_then_acquires():
    """HOLD (20 deg off home in yaw) -> HOME on the operator's command -> ACQUIRE when home is
    reached (auto_lock) -> HOLD; every HOME setpoint is at most HOME_SPEED_RAD_S * dt from the
    one before, towards home."""
    offset_deg, t_cmd = 20.0, 1.0
    r, spy = run_sim(1.6, initial_offset_deg=offset_deg, at=((t_cmd, command(CommandKind.HOME)),))
    ctl = r.controller
    assert [(s, why) for _, s, why in ctl.state_log][:4] == [
        ("ACQUIRE", "started"), ("HOLD", "locked on 100 features"), ("HOME", "homing"),
        ("ACQUIRE", "home reached")]
    assert states_of(ctl)[4:] == ["HOLD"] and ctl.state_log[4][2].startswith("locked on ")
    t_home, t_reached = entered(ctl, "HOME"), entered(ctl, "ACQUIRE", 1)
    start = spy.last_before(t_home)
    np.testing.assert_allclose(start, Q_HOME + np.radians([offset_deg, 0, 0]), atol=1e-9)
    # the move: the setpoints of the HOME frames and of the frame that reached home
    moves = [(t, q) for t, s, q in spy.calls if t_home <= t <= t_reached]
    ts = np.array([t_home - 1 / FPS] + [t for t, _ in moves])
    qs = np.array([start] + [q for _, q in moves])
    steps = np.abs(np.diff(qs, axis=0))
    # (per frame period; a write may wait up to 2 write_margin_s off the firmware's compute
    # instant, ServoEstimate.write_holdoff_s, which moves the write stamps, not the steps)
    slack = 2 * ctl.cfg.control.feedforward.write_margin_s
    assert np.all(steps <= HOME_SPEED_RAD_S * (np.diff(ts)[:, None] + slack) + 1e-9)
    dist = np.abs(qs - Q_HOME).max(1)
    assert np.all(np.diff(dist) < 0)                       # always towards home
    # at the home speed, not slower: 20 deg at 90 deg/s and 45 frames/s are 10 frames
    assert len(moves) == math.ceil(math.radians(offset_deg) / (HOME_SPEED_RAD_S / FPS) - 1e-9)
    assert dist[-1] < HOME_DONE_RAD
    assert ctl.tracker.locks == 2                          # the old reference was dropped


def test_move_joints_is_a_home_move_then_idle():
    """HOLD -> HOME (Controller.move_joints, the sim's pointing move) -> IDLE when the move is
    done; the setpoints go to the target at the home speed, then stay there."""
    t_move, yaw_deg = 0.5, 10.0
    q_to = Q_HOME + np.radians([yaw_deg, 0.0, 0.0])
    r, spy = run_sim(1.2, at=((t_move, lambda c: c.move_joints(q_to)),))
    ctl = r.controller
    assert [(s, why) for _, s, why in ctl.state_log][2:] == [("HOME", "moving"),
                                                             ("IDLE", "move done")]
    t_home, t_idle = entered(ctl, "HOME"), entered(ctl, "IDLE")
    moves = [q for t, s, q in spy.calls if t_home <= t <= t_idle]
    qs = np.array([spy.last_before(t_home)] + moves)
    assert np.all(np.abs(np.diff(qs, axis=0)) <= HOME_SPEED_RAD_S / FPS + 1e-9)
    assert len(moves) == math.ceil(math.radians(yaw_deg) / (HOME_SPEED_RAD_S / FPS) - 1e-9)
    idle = spy.sent_between(t_idle, math.inf)
    assert len(idle) > 10 and all(np.array_equal(q, q_to) for q in idle)
    assert not ctl.tracker.locked


def test_commands_are_refused_in_the_states_the_table_excludes():
    """set_gains in FAULT is refused by the command table (not by a check of its own), and
    its bound comes from the controller's own config (camera.fps)."""
    from gimbal_vbac.service.commands import COMMANDS
    from gimbal_vbac.telemetry import Command, CommandKind, State
    cfg = replace_in(load_config(SIM_CONFIG), "camera.fps", 20.0)      # lambda0 <= 5
    ctl = Controller(cfg, LateCamera(fail=0, clock=SteppingClock()), None, MonotonicClock(),
                     camera=load_calibration(cfg.calibration.file))
    gains = {"lambda0": 4.0, "lambda_inf": 2.0, "slope": 10.0}
    ctl.state = State.FAULT
    ctl._fault_reason = "camera: gone"
    res = ctl._apply(Command(CommandKind.SET_GAINS, gains))
    assert not res.ok and res.message == "in FAULT (camera: gone)"
    refused = [k for k, spec in COMMANDS.items() if State.FAULT not in spec.states]
    assert CommandKind.SET_GAINS in refused and CommandKind.STOP not in refused
    ctl.state = State.HOLD
    assert ctl._apply(Command(CommandKind.SET_GAINS, gains)).ok
    assert ctl.core.gains == (4.0, 2.0, 10.0)
    res = ctl._apply(Command(CommandKind.SET_GAINS, dict(gains, lambda0=6.0)))
    assert not res.ok and "args.lambda0: expected a value <= 5 " in res.message
    assert ctl.core.gains == (4.0, 2.0, 10.0)
