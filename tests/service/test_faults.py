"""The faults the controller notices and survives (docs/control.md, "Faults"), each injected
into the closed-loop simulator on the virtual clock (sim.harness.FaultPlan, the same as
`sim --inject`) and asserted by the state sequence, the setpoints sent and the report's
`injected` entry (when it was noticed, when HOLD was back, the joint speed after it).

The base turns slowly (5 deg/s in yaw): the hold law has to move its setpoints, so a held or
a missing setpoint is told apart from a live one, and the joint speed after a fault is the
resume limiter's, not the hand's.
"""

import math

import numpy as np
import pytest

from gimbal_vbac.config import SIM_CONFIG, load_config
from gimbal_vbac.sim.harness import FaultPlan
from gimbal_vbac.telemetry import Command, CommandKind

from controller_helpers import DRIFT_DEG_S, FPS, entered, run_sim, states_of  # noqa: F401

CFG = load_config(SIM_CONFIG)
RESUME_RAD_S = math.radians(CFG.control.resume_speed_deg_s)
LOWER, UPPER = np.radians(CFG.kinematics.joint_lower_deg), np.radians(CFG.kinematics.joint_upper_deg)


def inject(*specs):
    return FaultPlan.parse(list(specs))


def resume_steps_ok(spy, t_from: float, n: int = 8) -> float:
    """The largest step between consecutive setpoints sent after t_from (rad), over n frames."""
    qs = np.array([q for t, _, q in spy.calls if t >= t_from][:n + 1])
    return float(np.abs(np.diff(qs, axis=0)).max())


def no_setpoint_at_a_limit(spy) -> bool:
    q = np.array([q for _, _, q in spy.calls])
    return bool(((q > LOWER + 1e-6) & (q < UPPER - 1e-6)).all())


def test_latched_failsafe_after_a_host_stall_is_a_fault_rearmed_from_the_held_pose(drift_csv):
    """A 0.5 s stall of the host (> hold_ms 250 ms) latches the firmware's failsafe; the next
    STATUS says so: FAULT (firmware: failsafe latched), no setpoint while in it, re-armed
    (CLEAR_FAILSAFE, ENABLE) from the servos' held pose, back to HOLD; the first setpoints
    move at the resume speed at most."""
    plan, injected = inject("host-stall@1.5+0.5")
    r, spy = run_sim(4.0, motion=drift_csv, faults=plan, injected=injected)
    ctl = r.controller
    assert states_of(ctl) == ["ACQUIRE", "HOLD", "FAULT", "RECOVER", "HOLD"]
    why = [w for _, s, w in ctl.state_log if s == "FAULT"][0]
    assert why.startswith("firmware: ") and "failsafe" in why
    t_fault, t_back = entered(ctl, "FAULT"), entered(ctl, "HOLD", 1)
    assert spy.sent_between(t_fault, entered(ctl, "RECOVER")) == []
    assert ctl.stats.firmware_failsafes == 1 and r.report["firmware_failsafes"] == 1
    assert resume_steps_ok(spy, t_back) <= RESUME_RAD_S / FPS + 1e-6
    inj = r.report["injected"][0]
    assert inj["kind"] == "host-stall" and inj["detected_after_s"] <= 0.3
    assert inj["recovered_after_s"] <= 2.0
    assert no_setpoint_at_a_limit(spy)


def test_firmware_reset_with_the_port_open_rearms_with_a_preset_not_from_the_centres(drift_csv):
    """A firmware reset behind an open port: the link sees the new boot id, reconnects; the
    controller presets the servos' pose before ENABLE, so the pulses never pass through the
    centres (the pose is ~5 deg of yaw away from them by then) and nothing jumps."""
    plan, injected = inject("firmware-reset@2.0")
    r, spy = run_sim(4.5, motion=drift_csv, faults=plan, injected=injected)
    ctl = r.controller
    assert "FAULT" in states_of(ctl) and states_of(ctl)[-1] == "HOLD"
    assert ctl.link.stats().firmware_resets == 1
    t_fault, t_back = entered(ctl, "FAULT"), entered(ctl, "HOLD", 1)
    before, after = spy.last_before(t_fault), spy.first_from(t_back)
    # no restart from the centres (yaw 0): at most the base's turn meanwhile, one frame more
    turn = math.radians(DRIFT_DEG_S * (t_back - t_fault + 1 / FPS))
    assert abs(after[0] - before[0]) <= turn and abs(before[0]) > 2 * turn
    assert resume_steps_ok(spy, t_back) <= RESUME_RAD_S / FPS + 1e-6
    inj = r.report["injected"][0]
    assert inj["detected_after_s"] <= 0.3 and inj["recovered_after_s"] <= 2.0
    assert inj["max_joint_speed_deg_s_after"] <= CFG.control.resume_speed_deg_s * 1.1


def test_frozen_camera_is_a_fault_within_0_3_s_and_the_setpoints_stop(drift_csv):
    """The same image again and again with fresh stamps: a camera FAULT within 0.3 s (not a
    disturbance to cancel), no setpoints meanwhile, HOLD again once the images change."""
    plan, injected = inject("camera-freeze@1.5+1.0")
    r, spy = run_sim(6.0, motion=drift_csv, faults=plan, injected=injected)
    ctl = r.controller
    assert states_of(ctl)[:3] == ["ACQUIRE", "HOLD", "FAULT"] and states_of(ctl)[-1] == "HOLD"
    t_fault = entered(ctl, "FAULT")
    assert 1.5 < t_fault <= 1.5 + 0.3
    assert [w for _, s, w in ctl.state_log if s == "FAULT"][0].startswith("camera frozen: ")
    assert spy.sent_between(t_fault, 2.5) == []
    assert ctl.stats.camera_freezes == 1
    inj = r.report["injected"][0]
    assert inj["detected_after_s"] <= 0.3 and inj["recovered_after_s"] <= 2.0
    assert inj["max_error_deg_after"] < 0.5
    assert no_setpoint_at_a_limit(spy)


def test_stamps_going_backwards_are_dropped_and_counted(drift_csv):
    """Frames stamped half a second in the past: dropped and counted (frames_stale), never
    given to the law (a negative time step would run the setpoints to the limits); the
    setpoints after the gap are rate-limited from the held pose."""
    plan, injected = inject("stamps-backwards@1.5+0.5")
    r, spy = run_sim(4.0, motion=drift_csv, faults=plan, injected=injected)
    ctl = r.controller
    assert "FAULT" not in states_of(ctl)
    assert r.report["frames_stale"] == round(0.5 * FPS)           # every frame of the window
    assert spy.sent_between(1.5 + 0.01, 2.0) == []
    assert resume_steps_ok(spy, 2.0) <= RESUME_RAD_S / FPS + 1e-6
    assert no_setpoint_at_a_limit(spy)
    assert r.report["injected"][0]["detected_after_s"] <= 0.05


def test_recover_that_does_not_relock_takes_a_new_reference_and_never_drifts(drift_csv):
    """RECOVER that has not re-locked within control.recover_timeout_s: a new reference at the
    current view (ACQUIRE -> HOLD), counted as a re-acquisition; the setpoint held meanwhile."""
    timeout = CFG.control.recover_timeout_s

    def lose(controller):
        update = controller.tracker.update

        def losing(frame):
            res = update(frame)
            if 1.0 <= frame.t_capture_s < 1.0 + timeout + 1.0:
                res = type(res)(**{**res.__dict__, "lost": True})
            return res
        controller.tracker.update = losing

    r, spy = run_sim(1.0 + timeout + 2.0, motion=drift_csv, setup=lose)
    ctl = r.controller
    seq = states_of(ctl)
    assert seq[:3] == ["ACQUIRE", "HOLD", "RECOVER"] and "ACQUIRE" in seq[3:]
    t_rec = entered(ctl, "RECOVER")
    t_acq = entered(ctl, "ACQUIRE", 1)
    assert t_acq - t_rec == pytest.approx(timeout, abs=1.5 / FPS)
    held = spy.sent_between(t_rec + 0.05, t_acq)
    assert held and all(np.array_equal(q, held[0]) for q in held)   # never drifts
    assert ctl.stats.recover_timeouts == 1 and ctl.stats.reacquisitions >= 1


def test_hold_is_refused_while_no_frames_arrive_and_release_stays_in_fault(drift_csv):
    """With the camera gone: release keeps FAULT (IDLE once it is over), and hold is refused
    instead of entering HOLD without frames."""
    plan, _ = inject("camera-unplug@1.0+2.0")
    results: list = []
    r, spy = run_sim(2.5, motion=drift_csv, faults=plan, check_ok=False, results=results,
                     at=((1.5, lambda c: c.command(Command(CommandKind.RELEASE))),
                         (1.8, lambda c: c.command(Command(CommandKind.HOLD)))))
    ctl = r.controller
    assert states_of(ctl) == ["ACQUIRE", "HOLD", "FAULT"]
    (_, release), (_, hold) = results
    assert release.ok and "still in FAULT" in release.message
    assert not hold.ok
    assert ctl.state.value == "FAULT"


def test_enable_and_clear_answer_with_what_the_firmware_answered():
    """enable re-arms through the firmware (its answer is the command's); without a link the
    commands say so."""
    results: list = []
    r, spy = run_sim(1.5, check_ok=False, results=results,
                     at=((0.5, lambda c: c.command(Command(CommandKind.CLEAR_FAILSAFE))),
                         (0.7, lambda c: c.command(Command(CommandKind.DISABLE))),
                         (0.9, lambda c: c.command(Command(CommandKind.ENABLE)))))
    (_, clear), (_, disable), (_, enable) = results
    assert clear.ok and "failsafe cleared" in clear.message
    assert disable.ok and "disabled" in disable.message
    assert enable.ok and "firmware enabled" in enable.message
    fw = r.controller.source.fw
    assert fw.enabled
