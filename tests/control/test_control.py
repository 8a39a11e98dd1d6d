"""Control core by value: a kinematic loop with a turning base, servo lag and latency.

The world: points on a plane 2 m in front of the home camera, fixed in the world. The base
(the hand) turns about the wrist centre; the true joints follow the setpoints through a
firmware that samples them every 20 ms and servos with a 20 ms first-order lag; frames are
exposed 22 ms before their capture stamp and processed in 2 ms. Nothing here is the
simulator: it is the smallest world in which the laws' lag and the feed-forward's
compensation show as numbers.
"""

import math

import numpy as np
import pytest

from gimbal_vbac.config import SIM_CONFIG, load_config, replace_in
from gimbal_vbac.control.core import ControlCore, rotation_error_deg
from gimbal_vbac.control.laws import SampleWindow
from gimbal_vbac.control.output import make_output
from gimbal_vbac.control.servo_estimate import JointResponse, ServoEstimate
from gimbal_vbac.control.ibvs import project_to_camera, target_grid
from gimbal_vbac.control.kinematics import (forward_kinematics, homogeneous, invert_homogeneous, rotation_angle,
                                   rpy_deg_to_matrix, so3_exp)

FPS = 45.0
CAM_LAT = 0.022
PROC = 0.002


def run_loop(law, base_rate_rad_s, t_end=4.0, lam=6.0, seed=0, sine_hz=None, grid=True,
             guard=False):
    """The bare core on a plant that is its model. ``guard=False``: the feedforward law at its
    full level throughout (what these tests measure); with the guard it starts at the rate
    level and tries the full one only once the timing estimate confirms the model, which
    needs the controller's background estimation (not run here)."""
    cfg = load_config(SIM_CONFIG)
    cfg = replace_in(cfg, "control.law", law)
    cfg = replace_in(cfg, "control.feedforward.guard", guard)
    cfg = replace_in(cfg, "control.gain", type(cfg.control.gain)(lam, lam, 0.0))
    core = ControlCore(cfg)
    L = cfg.kinematics.wrist_offset_m
    q_home = np.radians(cfg.kinematics.home_deg)
    P_c = target_grid(2.0, 0.3, 4)
    mount = cfg.kinematics.camera_mount
    eMc = invert_homogeneous(homogeneous(rpy_deg_to_matrix(*mount.rpy_deg), np.asarray(mount.translation_m)))
    T_home = forward_kinematics(q_home, L) @ eMc            # camera pose at home, base frame
    P_w = P_c @ T_home[:3, :3].T + T_home[:3, 3]
    s_star, _ = project_to_camera(invert_homogeneous(T_home), P_w)

    def base_R(t):
        ang = base_rate_rad_s * t if sine_hz is None else \
            base_rate_rad_s / (2 * math.pi * sine_hz) * math.sin(2 * math.pi * sine_hz * t)
        return so3_exp(np.array([0.0, 0.0, ang]))

    # True servos: at each 20 ms period (random phase) the firmware takes the last setpoint
    # received and extrapolates it with its rate (capped at 60 ms); the servo lags 20 ms.
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 0.02)
    q_true = q_home.copy()
    target = q_home.copy()
    pending = []              # (t_write, q, rate) not yet received
    active = (0.0, q_home.copy(), np.zeros(3))
    core.reset(q_home, 0.0)
    if grid:   # what the firmware clock sync gives the core: where the 20 ms periods end
        core.servo.set_period_grid(phase, 0.02, transport_s=0.0)
    dt_sim = 0.0005
    t = 0.0
    next_frame = 1.0 / FPS
    errs = []
    hist = []                 # (t, q_true) for exposure lookup
    next_period = phase
    while t < t_end:
        t += dt_sim
        if t >= next_period:
            next_period += 0.02
            while pending and pending[0][0] <= t:
                active = pending.pop(0)
            t_rx, q_sp, rate = active
            target = q_sp + rate * min(t - t_rx, 0.060)
        q_true = target + (q_true - target) * math.exp(-dt_sim / 0.02)
        hist.append((t, q_true.copy()))
        if t >= next_frame:
            t_cap = next_frame
            next_frame += 1.0 / FPS
            t_exp = t_cap - CAM_LAT
            q_exp = min(hist, key=lambda h: abs(h[0] - t_exp))[1]
            T = np.eye(4)
            T[:3, :3] = base_R(t_exp)
            T = T @ forward_kinematics(q_exp, L) @ eMc
            s, _ = project_to_camera(invert_homogeneous(T), P_w)
            # pointing error: camera orientation vs. the reference (home with base at rest)
            errs.append((t_exp, math.degrees(rotation_angle(T[:3, :3] @ T_home[:3, :3].T))))
            out = core.step(s, s_star, t_cap, t_cap + PROC, 1.0 / FPS)
            pending.append((t_cap + PROC, out.q_cmd_rad.copy(), out.q_rate_rad_s.copy()))
            core.commanded(t_cap + PROC)
            if len(hist) > 400:
                del hist[:200]
    e = np.array(errs)
    return e[:, 0], e[:, 1]


def steady(t, e, after=2.0):
    return e[t > after]


# 20 deg/s for 4 s = 80 deg of base yaw: within the +-90 deg yaw limit.
def test_proportional_lags_by_rate_over_gain():
    w = math.radians(20.0)
    for lam in (4.0, 8.0):
        t, e = run_loop("proportional", w, lam=lam)
        ss = steady(t, e).mean()
        # The setpoint ramps at omega only when lambda * error = omega: error = omega / lambda.
        assert ss == pytest.approx(20.0 / lam, rel=0.05), (lam, ss)


def test_feedforward_removes_constant_rate_lag():
    w = math.radians(20.0)
    t, e_p = run_loop("proportional", w)
    t2, e_f = run_loop("feedforward", w)
    ss_f = steady(t2, e_f)
    # What is left is the ripple of 50 Hz servo pulses through a 20 ms lag, against
    # omega/lambda = 3.3 deg for the proportional law.
    assert ss_f.max() < 0.06, ss_f.max()
    assert ss_f.mean() < 0.02 * steady(t, e_p).mean()


def test_feedforward_set_params_moves_the_fit_window():
    """set_params' filter_hz sets the disturbance fit's window, 1 / (2 filter_hz) s: at 45
    fps, 5 Hz keeps the 5 newest samples (0.1 s: 4.5 periods), 1 Hz the last 0.5 s (23)."""
    from dataclasses import replace
    cfg = replace_in(load_config(SIM_CONFIG), "control.law", "feedforward")
    law = ControlCore(cfg).law_impl
    assert law.disturbance.filter_hz == cfg.control.feedforward.filter_hz == 5.0

    def window_after_one_second():
        law.disturbance.reset(np.zeros(3))
        for k in range(46):
            law.disturbance.update(np.full(3, 1e-3 * k), k / 45.0)
        return len(law.disturbance.window)

    assert window_after_one_second() == 5
    law.set_params(replace(cfg.control.feedforward, filter_hz=1.0))
    assert law.disturbance.filter_hz == 1.0
    assert window_after_one_second() == 23


def test_guard_without_a_timing_estimate_stays_at_the_rate_level():
    """With the guard and no confirmed timing the law keeps the rate level: no extrapolated
    rate to the firmware, so a constant base rate leaves the firmware period's lag (0.54 deg
    mean at 20 deg/s), a sixth of the proportional law's omega/lambda (3.3 deg)."""
    w = math.radians(20.0)
    t, e_p = run_loop("proportional", w)
    t2, e_g = run_loop("feedforward", w, guard=True)
    ss_g, ss_p = steady(t2, e_g), steady(t, e_p)
    assert 0.1 < ss_g.mean() < 0.2 * ss_p.mean(), (ss_g.mean(), ss_p.mean())


def test_feedforward_tracks_sine_within_a_degree():
    w = math.radians(60.0)  # 0.5 Hz, 60 deg/s peak (the sine profile)
    t, e_f = run_loop("feedforward", w, t_end=6.0, sine_hz=0.5)
    t, e_p = run_loop("proportional", w, t_end=6.0, sine_hz=0.5)
    # the proportional law lags ~10 deg; ours leaves the servo ripple and prediction error
    assert steady(t, e_f).max() < 0.3
    assert steady(t, e_p).max() > 10 * steady(t, e_f).max()


def test_feedforward_without_clock_sync_still_beats_proportional():
    """Before the first STATUS the servo model assumes an average half-period delay."""
    w = math.radians(60.0)
    t, e_f = run_loop("feedforward", w, t_end=6.0, sine_hz=0.5, grid=False)
    t, e_p = run_loop("proportional", w, t_end=6.0, sine_hz=0.5, grid=False)
    assert steady(t, e_p).max() > 5 * steady(t, e_f).max()


def test_pid_centres_pan_tilt():
    t, e = run_loop("pid", math.radians(10.0), t_end=5.0)
    assert np.isfinite(e).all() and steady(t, e, 4.0).max() < 3.0


def test_hold_keeps_setpoint():
    core = ControlCore(load_config(SIM_CONFIG))
    q = np.radians([5.0, 80.0, -3.0])
    core.reset(q, 1.0)
    np.testing.assert_array_equal(core.hold().q_cmd_rad, q)


def test_step_rejects_bad_shapes():
    core = ControlCore(load_config(SIM_CONFIG))
    with pytest.raises(ValueError, match="N>=3"):
        core.step(np.zeros((2, 2)), np.zeros((2, 2)), 0.0, 0.0, 0.02)
    with pytest.raises(ValueError, match="dt_s"):
        core.step(np.zeros((4, 2)), np.zeros((4, 2)), 0.0, 0.0, 0.0)


@pytest.mark.parametrize("a, b", [(math.inf, math.inf), (-math.inf, -math.inf), (math.nan, 0.0),
                                  (0.0, math.nan), (math.inf, 0.0), (0.0, -math.inf),
                                  (math.nan, math.inf)])
@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")
def test_step_rejects_non_finite_features(a, b):
    """Any inf or nan in s or s* is rejected, also where e = s - s* cancels it (inf - inf
    is nan, not finite; the check goes through e e)."""
    core = ControlCore(load_config(SIM_CONFIG))
    s, s_star = np.full((4, 2), 0.01), np.zeros((4, 2))
    s[2, 1], s_star[2, 1] = a, b
    with pytest.raises(ValueError, match="s and s_star must be finite"):
        core.step(s, s_star, 0.0, 0.0, 0.02)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_step_accepts_finite_features_whose_squared_error_overflows():
    """e e overflows for |e| ~ 1e200 although every input is finite: the elementwise test
    decides then, as before (no "must be finite" error)."""
    core = ControlCore(load_config(SIM_CONFIG))
    s = np.array([[1e200, 0.0], [0.1, 0.0], [0.0, 0.1], [0.1, 0.1]])
    try:
        core.step(s, np.zeros((4, 2)), 0.0, 0.0, 0.02)
    except ValueError as exc:
        assert "must be finite" not in str(exc)


def test_servo_model_first_order_lag():
    m = ServoEstimate(np.zeros(3), 0.0, delay_s=0.01, lag_s=0.02)
    m.command(0.0, np.ones(3))
    m.advance(0.01)
    np.testing.assert_allclose(m.at(0.01), 0.0, atol=1e-12)          # not yet picked up
    q = m.advance(0.03)
    np.testing.assert_allclose(q, 1 - math.exp(-1.0), rtol=1e-9)      # one lag later
    np.testing.assert_allclose(m.predict(0.03, 0.02), 1 - math.exp(-2.0), rtol=1e-9)
    np.testing.assert_allclose(m.at(0.02), 1 - math.exp(-0.5), rtol=1e-9)   # from the history


def test_servo_model_ramp_and_cap():
    """A ramp target r = b t: the lag follows at b (t - tau) - b tau e^(-t/tau) ... until the cap."""
    tau, b = 0.02, 2.0
    m = ServoEstimate(np.zeros(3), 0.0, delay_s=0.0, lag_s=tau, extrapolation_cap_s=0.06)
    m.command(0.0, np.zeros(3), np.full(3, b))
    t = 0.05
    expected = b * (t - tau) + b * tau * math.exp(-t / tau)
    np.testing.assert_allclose(m.advance(t), expected, rtol=1e-9)
    # after the cap the target stops at b * 0.06 and the joint settles there
    np.testing.assert_allclose(m.advance(1.0), b * 0.06, rtol=1e-6)


def test_servo_model_commands_act_in_write_order():
    """A setpoint written later never acts earlier, even when the delay model shrinks
    (the clock sync switches from the average delay to the measured transport)."""
    m = ServoEstimate(np.zeros(3), 0.0, delay_s=0.010, lag_s=0.0)
    m.command(0.000, np.full(3, 1.0))              # acts at 0.010
    m.set_period_grid(0.0, 0.020, transport_s=0.001)
    m.command(0.005, np.full(3, 2.0))              # would act at 0.006: held back to 0.010
    np.testing.assert_allclose(m.at(0.008), 0.0)
    # at 0.010 both are active: the later one wins, as the firmware's latest-wins setpoint
    m.clear_period_grid()
    np.testing.assert_allclose(m.advance(0.012), 2.0)


def test_servo_model_history_queries_match_fresh_propagation():
    """at() into the past, from the newest-first search of the history, equals propagating
    a fresh model that saw only the commands up to then."""
    rng = np.random.default_rng(4)
    m = ServoEstimate(np.zeros(3), 0.0, delay_s=0.010, lag_s=0.02)
    writes = []
    t = 0.0
    for k in range(120):
        t += 1 / 45
        q, r = rng.normal(0, 0.3, 3), rng.normal(0, 0.5, 3)
        m.command(t, q, r)
        writes.append((t, q, r))
        m.advance(t + 0.001)
    for t_query in (t - 0.5, t - 0.1, t - 0.03, t - 0.011):
        fresh = ServoEstimate(np.zeros(3), 0.0, delay_s=0.010, lag_s=0.02)
        for tw, q, r in writes:
            if tw <= t_query:
                fresh.command(tw, q, r)
        np.testing.assert_allclose(m.at(t_query), fresh.advance(t_query), atol=1e-9)


class _ZipFormServo(ServoEstimate):
    """ServoEstimate's propagation as it was before it was written out per joint (git
    5858a12: zip and generators over the joints), for comparison."""

    def _held_target(self, t_p):
        t_act, q_c, rate, _ = self._cmds[self._active_index(t_p - self.lead_s + 1e-9)]
        dt = min(max(t_p - t_act, 0.0), self.cap_s)
        return tuple(qc + r * dt for qc, r in zip(q_c, rate))

    def _propagate_held(self, q, t, t_end):
        t0, period = self._grid
        tau = self.lag_s
        k = math.floor((t - t0) / period + 1e-9)
        while t < t_end:
            t_p = t0 + k * period
            seg_end = min(t_end, t_p + period)
            held = self._held_target(t_p)
            h = seg_end - t
            if self._wn[0]:
                p00, p01, p10, p11 = self._second_order_phis(h)[0]
                es = [qq - hd for qq, hd in zip(q[:3], held)]
                vs = q[3:]
                q = tuple(hd + p00 * e + p01 * v for hd, e, v in zip(held, es, vs)) + \
                    tuple(p10 * e + p11 * v for e, v in zip(es, vs))
            elif tau > 0:
                a = math.exp(-h / tau)
                q = tuple(hd + (qq - hd) * a for hd, qq in zip(held, q[:3])) + (0.0, 0.0, 0.0)
            else:
                q = held + (0.0, 0.0, 0.0)
            q = q[:6]
            t = seg_end
            k += 1
        return q[:6] + q[:3]                    # no play: the joints are the horns

    def _propagate_continuous(self, q, t, t_end):
        cmds = self._cmds
        i = self._active_index(t)
        tau = self.equivalent_lag_s
        q = q[:3]
        while t < t_end:
            t_act, q_c, rate, moving = cmds[i]
            t_next_cmd = cmds[i + 1][0] if i + 1 < len(cmds) else math.inf
            ramp_end = t_act + self.cap_s
            ramping = moving and t < ramp_end
            seg_end = min(t_end, t_next_cmd, ramp_end) if ramping else min(t_end, t_next_cmd)
            h = seg_end - t
            m = min(t - t_act, self.cap_s)
            r0 = [qc + r * m for qc, r in zip(q_c, rate)]
            if tau > 0:
                a = math.exp(-h / tau)
                if ramping:
                    q = tuple(r + b * (h - tau) + (qq - r + b * tau) * a
                              for r, b, qq in zip(r0, rate, q))
                else:
                    q = tuple(r + (qq - r) * a for r, qq in zip(r0, q))
            else:
                q = tuple(r + b * h for r, b in zip(r0, rate)) if ramping else tuple(r0)
            t = seg_end
            if t >= t_next_cmd:
                i += 1
        return tuple(q) + (0.0, 0.0, 0.0) + tuple(q)


@pytest.mark.parametrize("model", ["continuous", "continuous no lag", "held", "held no lag",
                                   "held second order"])
def test_servo_model_per_joint_is_the_zip_form_bit_for_bit(model):
    """The servo model written out per joint against its former zip form: advance / at /
    at_floats give the same bits over a run of random setpoints (some at rest), each delay
    model and response."""
    lag = 0.0 if "no lag" in model else 0.02
    kw = dict(natural_hz=8.0, damping=0.6) if "second" in model else {}
    a = ServoEstimate(np.zeros(3), 0.0, delay_s=0.010, lag_s=lag, **kw)
    b = _ZipFormServo(np.zeros(3), 0.0, delay_s=0.010, lag_s=lag, **kw)
    if model.startswith("held"):
        for m in (a, b):
            m.set_period_grid(0.0013, 0.02, 0.0005)
    rng = np.random.default_rng(len(model))
    t = 0.0
    for k in range(300):
        t += rng.uniform(0.8, 1.2) / 45
        got = a.advance(t + 0.001)
        assert np.array_equal(got, b.advance(t + 0.001))
        for dt in (-0.03, -0.022, -0.005, 0.0, 0.015):
            assert a.at_floats(t + dt) == tuple(b.at(t + dt).tolist())
        q, r = rng.normal(0, 0.3, 3), rng.normal(0, 0.5, 3) * (k % 7 != 0)
        a.command(t + 0.001, q, r)
        b.command(t + 0.001, q, r)


def test_sample_window_keeps_order_across_compaction_and_growth():
    """The preallocated window equals a plain list with the same drop rule, while it
    compacts (start reaches the end of the buffer) and grows (more live samples than it
    holds)."""
    w = SampleWindow(3, capacity=4)
    ref: list[tuple[float, np.ndarray]] = []
    for k in range(60):
        t, x = 0.1 * k, np.array([k, 2 * k, 3 * k], float)
        w.append(t, x)
        ref.append((t, x))
        keep = 3 if k < 20 or k > 45 else 10          # the live window grows past 4, then shrinks
        w.drop_before(t - 0.25, keep=keep)
        while len(ref) > keep and ref[0][0] < t - 0.25:
            ref.pop(0)
        assert len(w) == len(ref)
        np.testing.assert_array_equal(w.t, [r[0] for r in ref])
        np.testing.assert_array_equal(w.q, np.array([r[1] for r in ref]))


def test_rotation_error_from_homography():
    K = np.array([[277.0, 0, 160], [0, 277.0, 120], [0, 0, 1]])
    R = so3_exp(np.radians([1.0, -2.0, 0.5]))
    H = K @ R @ np.linalg.inv(K) * 3.7   # any scale
    expected = math.degrees(rotation_angle(R))
    assert rotation_error_deg(H, K) == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("grid", [False, True])
def test_servo_model_per_joint_responses_and_delays(grid):
    """Three joints with their own response (first order, two second orders) and their own
    delay: joint j of the per-joint model is joint j of a one-response model with joint j's
    response, queried delay_j earlier -- over a run of random setpoints, each query time."""
    joints = (JointResponse(0.03, None, 0.75, 0.004), JointResponse(0.02, 7.0, 0.55, 0.0),
              JointResponse(0.02, 13.0, 0.85, -0.002))
    per_joint = ServoEstimate(np.zeros(3), 0.0, delay_s=0.010, lag_s=0.02)
    per_joint.set_joints(joints)
    singles = [ServoEstimate(np.zeros(3), 0.0, delay_s=0.010, lag_s=j.lag_s,
                             natural_hz=j.natural_hz, damping=j.damping) for j in joints]
    models = [per_joint] + singles
    if grid:
        for m in models:
            m.set_period_grid(0.0013, 0.02, 0.0005)
    rng = np.random.default_rng(7)
    t = 0.0
    for k in range(200):
        t += rng.uniform(0.8, 1.2) / 45
        for m in models:
            m.advance(t + 0.001)
        for dt in (-0.03, -0.01, 0.0, 0.012):
            got = per_joint.at_floats(t + dt)
            want = [singles[j].at_floats(t + dt - joints[j].delay_s)[j] for j in range(3)]
            assert got == pytest.approx(want, abs=1e-12)
        q, r = rng.normal(0, 0.3, 3), rng.normal(0, 0.5, 3) * (k % 5 != 0)
        for m in models:
            m.command(t + 0.001, q, r)
    # and the joints really differ: the per-joint model is not one response for all
    spread = [singles[j].at_floats(t)[0] for j in range(3)]
    assert max(spread) - min(spread) > 1e-3
    assert per_joint.equivalent_lags_s == pytest.approx(
        (0.03, 2 * 0.55 / (2 * math.pi * 7.0), 2 * 0.85 / (2 * math.pi * 13.0)))


def test_servo_model_joint_follows_the_horn_through_its_play():
    """With play b between horn and joint, the joint (what the camera sees) moves only when
    the horn pushes it: it trails a rising horn by b/2, stands still while a reversing horn
    crosses the gap, then trails it by b/2 the other way."""
    b = math.radians(0.5)
    m = ServoEstimate(np.zeros(3), 0.0, delay_s=0.0, lag_s=0.0)
    m.set_joints((JointResponse(0.0, backlash_rad=b),) * 3)
    deg = math.radians
    horn_then_joint = [(1.0, 1.0 - 0.25), (2.0, 2.0 - 0.25), (1.9, 1.75), (1.6, 1.75),
                       (1.4, 1.4 + 0.25), (1.6, 1.65)]
    t = 0.0
    for horn_deg, joint_deg in horn_then_joint:
        t += 0.05
        m.command(t, np.full(3, deg(horn_deg)))
        got = m.advance(t + 0.01)
        np.testing.assert_allclose(got, deg(joint_deg), atol=1e-12)


def test_the_core_sends_the_horn_half_the_play_ahead():
    """The backlash inverse (ControlCore): while the setpoint rises the horn is sent b/2 above
    it, after the setpoint has come back a quarter of the play the horn goes b/2 below; noise
    smaller than that at rest does not throw the horn across the gap. Through the servo
    model's play the joint is then where the setpoint is."""
    b = math.radians(0.5)
    core = _core_with_play(b)
    home = core.wrist.home_rad
    h = b / 2
    steps = [0.2, 0.4, 0.6, 0.55, 0.5, 0.45, 0.3, 0.1, 0.12, 0.09, 0.11]   # deg, joint 0
    want_dir = [1, 1, 1, 1, 1, -1, -1, -1, -1, -1, -1]
    # the joint: at the setpoint, but while a reversal is within the hysteresis (0.55, 0.5:
    # the play not yet taken up; 0.12, 0.11: noise-sized moves back, the horn stays put)
    want_joint = [0.2, 0.4, 0.6, 0.6, 0.6, 0.45, 0.3, 0.1, 0.1, 0.09, 0.09]
    t = 0.0
    for q_deg, d, joint_deg in zip(steps, want_dir, want_joint):
        q = home + np.array([math.radians(q_deg), 0.0, 0.0])
        out = core.commit_floats(q.tolist(), [0.0] * 3, [0.0] * 3, [False] * 3, 1.0, 0.0, 0.0)
        assert out.q_cmd_rad[0] == pytest.approx(q[0] + d * h)
        np.testing.assert_array_equal(core.q_cmd, q)         # the law's setpoint stays
        t += 0.05
        core.commanded(t)
        joint = core.servo.advance(t + 0.02)[0]   # (acts actuation_delay_s later)
        assert joint == pytest.approx(home[0] + math.radians(joint_deg), abs=1e-12)
    # without play nothing is added
    plain = ControlCore(load_config(SIM_CONFIG))
    out = plain.commit_floats((home + 0.01).tolist(), [0.0] * 3, [0.0] * 3, [False] * 3,
                              1.0, 0.0, 0.0)
    np.testing.assert_array_equal(out.q_cmd_rad, home + 0.01)


def _core_with_play(b_rad: float) -> ControlCore:
    core = ControlCore(load_config(SIM_CONFIG))
    core.servo.set_joints((JointResponse(0.0, backlash_rad=b_rad),) * 3)
    core.reset(core.wrist.home_rad, 0.0)
    return core


def test_a_modes_setpoint_is_led_through_the_play_too():
    """adopt (a mode's setpoint, where the joint should be): the horn is sent half the play
    ahead of it as the hold law's is, the core keeps the joint's setpoint, and the play's
    direction carries on into the hold law's next setpoint."""
    b = math.radians(0.5)
    core = _core_with_play(b)
    home = core.wrist.home_rad
    for k in (1, 2, 3):                                  # a mode moving joint 0 up
        q = home + np.array([math.radians(0.2 * k), 0.0, 0.0])
        out = core.adopt(make_output(q, np.zeros(3), np.zeros(3, bool), 1.0, 0.0))
        np.testing.assert_array_equal(core.q_cmd, q)
        assert out.q_cmd_rad[0] == pytest.approx(q[0] + b / 2)
        assert out.q_cmd_rad[1:].tolist() == q[1:].tolist()   # joints not moved: no lead
        np.testing.assert_array_equal(out.q_cmd_rad, core.q_sent)
    q = home + np.array([math.radians(0.65), 0.0, 0.0])  # the hold law takes over, still up
    out = core.commit_floats(q.tolist(), [0.0] * 3, [0.0] * 3, [False] * 3, 1.0, 0.0, 0.0)
    assert out.q_cmd_rad[0] == pytest.approx(q[0] + b / 2)
    plain = ControlCore(load_config(SIM_CONFIG))          # without play: unchanged
    q = plain.wrist.home_rad + 0.01
    o = make_output(q, np.zeros(3), np.zeros(3, bool), 1.0, 0.0)
    assert plain.adopt(o) is o and plain.q_sent is plain.q_cmd


def test_a_handover_keeps_the_horns_lead_through_the_play():
    """A mode hands back while the joint moves up: the horn keeps leading by half the play
    (a reset of the play there stepped the horn back by it as the hold law took over)."""
    b = math.radians(0.5)
    core = _core_with_play(b)
    home = core.wrist.home_rad
    for k in (1, 2, 3, 4):                               # a mode moving joint 0 up
        q = home + np.array([math.radians(0.2 * k), 0.0, 0.0])
        out = core.adopt(make_output(q, np.zeros(3), np.zeros(3, bool), 1.0, 0.0))
    sent = out.q_cmd_rad.copy()
    core.handover(q, np.array([math.radians(10.0), 0.0, 0.0]), 0.1)
    np.testing.assert_array_equal(core.q_sent, sent)     # no step back
    np.testing.assert_array_equal(core.hold().q_cmd_rad, sent)
    q2 = q + np.array([math.radians(0.1), 0.0, 0.0])     # the hold law, still up
    out = core.commit_floats(q2.tolist(), [0.0] * 3, [0.0] * 3, [False] * 3, 1.0, 0.0, 0.0)
    assert out.q_cmd_rad[0] == pytest.approx(q2[0] + b / 2)


def test_a_setpoint_rising_from_the_limited_one_keeps_the_plays_direction():
    """After adopt_sent pulled the law's setpoint back (the resume limiter), the law's next
    setpoint, above the limited one but below where the unlimited one had been, is still a
    move up: the horn keeps its lead (the play's reference follows the setpoint taken)."""
    b = math.radians(0.5)
    core = _core_with_play(b)
    home = core.wrist.home_rad
    up = home + np.array([math.radians(1.0), 0.0, 0.0])
    core.commit_floats(up.tolist(), [0.0] * 3, [0.0] * 3, [False] * 3, 1.0, 0.0, 0.0)
    limited = home + np.array([math.radians(0.3) + b / 2, 0.0, 0.0])   # a horn target
    core.adopt_sent(make_output(limited, np.zeros(3), np.zeros(3, bool), 1.0, 0.0))
    q = home + np.array([math.radians(0.4), 0.0, 0.0])
    out = core.commit_floats(q.tolist(), [0.0] * 3, [0.0] * 3, [False] * 3, 1.0, 0.0, 0.0)
    assert out.q_cmd_rad[0] == pytest.approx(q[0] + b / 2)


def test_the_resume_limit_on_the_horn_leaves_the_laws_setpoint_without_the_play():
    """adopt_sent (the resume limiter's output: a limit on what is sent): it goes out as it
    is, and the law's setpoint becomes it less the horn's lead -- not the horn's target, which
    would add half the play to the law's setpoint while the limiter runs."""
    b = math.radians(0.5)
    core = _core_with_play(b)
    home = core.wrist.home_rad
    q = home + np.array([math.radians(1.0), math.radians(-1.0), 0.0])
    core.commit_floats((home + np.array([0.0, 0.0, 0.0])).tolist(), [0.0] * 3, [0.0] * 3,
                       [False] * 3, 1.0, 0.0, 0.0)
    out = core.commit_floats(q.tolist(), [0.0] * 3, [0.0] * 3, [False] * 3, 1.0, 0.0, 0.0)
    lead = np.array([b / 2, -b / 2, 0.0])
    np.testing.assert_allclose(out.q_cmd_rad, q + lead, atol=1e-15)
    limited = home + np.array([math.radians(0.3), math.radians(-0.2), 0.0])   # horn targets
    o = make_output(limited, np.zeros(3), np.zeros(3, bool), 1.0, 0.0)
    assert core.adopt_sent(o) is o
    np.testing.assert_array_equal(core.q_sent, limited)
    np.testing.assert_allclose(core.q_cmd, limited - lead, atol=1e-15)
    # the next setpoint of the law, further on: the horn keeps leading the same way
    q2 = home + np.array([math.radians(1.1), math.radians(-1.1), 0.0])
    out = core.commit_floats(q2.tolist(), [0.0] * 3, [0.0] * 3, [False] * 3, 1.0, 0.0, 0.0)
    np.testing.assert_allclose(out.q_cmd_rad, q2 + lead, atol=1e-15)


def test_the_timing_estimate_replays_the_joints_setpoint_not_the_horns():
    """The estimator models the servo without play (the core takes the play up): what the
    law's commanded hook gets is the joint's setpoint, while the servo model gets the horn's
    target."""
    b = math.radians(0.5)
    core = _core_with_play(b)
    seen = []
    core.law_impl.commanded = lambda t, q, rate: seen.append(q)
    q = core.wrist.home_rad + np.array([math.radians(0.4), 0.0, math.radians(-0.4)])
    core.commit_floats(q.tolist(), [0.0] * 3, [0.0] * 3, [False] * 3, 1.0, 0.0, 0.0)
    core.commanded(0.05)
    np.testing.assert_allclose(core.servo.last_command[1], q + [b / 2, 0.0, -b / 2],
                               atol=1e-15)
    np.testing.assert_allclose(seen[-1], q, atol=1e-15)


def test_write_holdoff_keeps_arrivals_off_the_firmwares_compute_instant():
    """Periods start at 0 + k 20 ms, the firmware computes each pulse 1 ms before (19, 39 ms,
    ...), a write reaches it 0.5 ms later: a setpoint arriving within 0.8 ms of a compute
    instant waits until 0.8 ms after it; others go at once; without the grid nothing waits."""
    m = ServoEstimate(np.zeros(3), 0.0, delay_s=0.01, lag_s=0.02)
    assert m.write_holdoff_s(0.0183, 0.0008) == 0.0
    m.set_period_grid(0.0, 0.020, 0.0005)
    cases = {0.0175: 0.0, 0.0183: 0.0010, 0.0190: 0.0003, 0.0192: 0.0001, 0.0193: 0.0,
             0.0379: 0.0014, 0.0400: 0.0, 0.0171: 0.0, 0.0178: 0.0015}
    for t_write, hold in cases.items():
        assert m.write_holdoff_s(t_write, 0.0008) == pytest.approx(hold, abs=1e-12), t_write
        arrival = t_write + hold + 0.0005
        nearest = round((arrival + 0.001) / 0.02) * 0.02 - 0.001
        assert abs(arrival - nearest) >= 0.0008 - 1e-12
    assert m.write_holdoff_s(0.0183, 0.0) == 0.0



def test_write_holdoff_margin_is_at_most_a_quarter_of_a_short_period():
    """At 400 Hz (2.5 ms periods) a 1.5 ms margin would cover every arrival: it is capped at a
    quarter period, so a held setpoint lands clear of both compute instants around it."""
    m = ServoEstimate(np.zeros(3), 0.0, delay_s=0.01, lag_s=0.02)
    m.set_period_grid(0.0, 0.0025, 0.0005)
    cap = 0.25 * 0.0025
    held = 0
    for t_write in np.linspace(0.01, 0.02, 401):
        hold = m.write_holdoff_s(float(t_write), 0.0015)
        held += hold > 0
        assert hold < 2 * cap + 1e-12
        arrival = t_write + hold + 0.0005
        k = round((arrival + 0.001) / 0.0025)
        assert abs(arrival - (k * 0.0025 - 0.001)) >= cap - 1e-12
    assert 0.4 < held / 401 < 0.6          # 2 cap / period of the arrivals wait
