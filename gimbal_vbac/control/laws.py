"""The control laws: one class per law behind one interface (:class:`Law`).

``proportional``  the thesis's law, q_dot = -lambda (L cVe eJe)^+ (s - s*), integrated into
                  the position setpoint at frame time. A base turning at rate w leaves a
                  steady error of about w / lambda, plus what the latency adds.
``feedforward``   ours (docs/control.md): the same Gauss-Newton step, plus the image-error
                  rate not caused by our own joints, e_t = e_dot - J q_dot_servo, estimated
                  each frame, filtered, and compensated (q_dot_ff = -J^+ e_t); the error is
                  predicted to the time the command takes effect (camera latency + measured
                  pipeline latency + actuation delay), and the servo lag is led.
``pid``           a pan/tilt PID on the feature centroid, like hobby trackers (no roll): a
                  benchmark baseline.

Each law keeps its own state between frames and reads the shared part from the
:class:`~gimbal_vbac.control.core.ControlCore` it runs in: the last setpoint, the servo
estimate, the wrist, the gain. Conventions as in :mod:`gimbal_vbac.control.core`.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Optional, Protocol

import numpy as np

from ..config import Config
from .disturbance import DisturbanceFit, SampleWindow, predict_setpoint
from .ibvs import feature_jacobian, integrate_setpoint, interaction_for
from .kinematics import ee_jacobian
from .guard import TimingModel, TrialGuard
from .hand_predictor import HandPredictor
from .loop_estimate import LoopEstimator
from .output import ControlOutput

if TYPE_CHECKING:
    from .core import ControlCore

__all__ = ["Law", "ProportionalLaw", "FeedforwardLaw", "PidLaw", "SampleWindow", "make_law"]

log = logging.getLogger(__name__)


class Law(Protocol):
    """What the core asks of a law."""

    name: str

    def reset(self, q_cmd_rad: np.ndarray) -> None:
        """Servoing starts (again) from setpoint ``q_cmd_rad``: forget the past."""

    def step(self, core: "ControlCore", s: np.ndarray, s_star: np.ndarray, e: np.ndarray,
             t_exp: float, t_now_s: float, dt_s: float) -> ControlOutput:
        """One frame: s, s_star (N, 2) normalized, e = (s - s_star) stacked (2N,), t_exp the
        exposure time (s), t_now_s when the setpoint is written, dt_s the frame period. The
        inputs are checked by the core (``core.error_sq`` then holds e e); the law commits its
        setpoint with ``core.commit``."""


class ProportionalLaw:
    """q_dot = -lambda J^+ e (the thesis), integrated at frame time."""

    name = "proportional"

    def __init__(self, cfg: Config):
        pass

    def reset(self, q_cmd_rad: np.ndarray) -> None:
        pass

    def step(self, core, s, s_star, e, t_exp, t_now_s, dt_s):
        dq_ls = core.gauss_newton_step(s, s_star, core.servo.at(t_exp))
        lam = core.gain._value(float(np.abs(e).max()))
        q_dot = -lam * dq_ls
        q_new, at_limit = core.integrate(q_dot, dt_s)
        return core.commit(q_new, q_dot, np.zeros(3), at_limit, lam, math.sqrt(core.error_sq),
                           0.0)


class FeedforwardLaw:
    """Ours: cancel the disturbance the image shows, predicted over the loop's latency.

    Robust to a plant it does not know exactly (docs/control.md, "Robustness"): a guard
    (:class:`TrialGuard`) runs the law at one *arm* -- a prediction level and a timing model --
    and measures the image error it leaves. It starts at the rate level and tries the full one
    for a trial while, but starts a trial only while the online estimate
    (:class:`~gimbal_vbac.control.loop_estimate.LoopEstimator`: camera latency and servo
    response from the tracking residual) confirms the config's timing (:meth:`_full_ok`); it
    keeps the trial when the measured error is clearly lower, goes back (and waits twice as
    long before the next try) when not, and steps down at once when the error blows up, for
    good once an incumbent diverged. (Trials of the estimator's own timing are supported by
    the guard and switched off here, TRY_ESTIMATED_TIMING.) Levels, most
    aggressive first (:data:`LEVELS`): full (rate, acceleration, the firmware's
    extrapolation) -> rate only -> none -> the proportional law. Every change is a guard
    event (logged, counted, in telemetry and the sim report).
    """

    name = "feedforward"
    # The prediction levels, most aggressive first: (name, acceleration term, rate term and
    # the firmware's extrapolation, prediction horizon) as factors.
    LEVELS = (("full", 1.0, 1.0, 1.0), ("rate", 0.0, 0.0, 1.0), ("none", 0.0, 0.0, 0.0),
              ("proportional", 0.0, 0.0, 0.0))
    FULL, RATE, NONE, PROPORTIONAL = range(4)
    START_LEVEL = RATE           # with the guard on: where a new law starts (then it tries up)
    ESTIMATE_PERIOD_S = 0.25
    MAX_EVENTS = 200
    CLAMP_SIGMAS = 3.0           # the learned prediction's leeway about the quadratic's
    GAP_S = 0.1                  # a longer gap between frames restarts the q* fit

    def __init__(self, cfg: Config):
        ff = cfg.control.feedforward
        self.filter_hz = ff.filter_hz
        self.latency_compensation = ff.latency_compensation
        self.actuation_delay_s = ff.actuation_delay_s
        self.correction_gain = ff.correction_gain
        self.estimate_timing = ff.estimate_timing
        self.guard_enabled = ff.guard
        self.estimator = LoopEstimator(ff.camera_latency_s, ff.servo_lag_s)
        self.config_model = TimingModel.of(ff)
        # the timing the config section states (set_params compares the operator's new one
        # with it; a plant file's per-servo model replaces config_model, not this)
        self._ff_model = self.config_model
        self.guard = TrialGuard(self.START_LEVEL if ff.guard else self.FULL, self.config_model)
        self.guard_events: list[tuple[float, str, str, str]] = []   # (t, from, to, why)
        self.guard_event_count = 0
        self._t_estimate = -math.inf
        self._evaluation = None          # the estimator's evaluation in progress (a generator)
        # q*, its rate and acceleration (control/disturbance.py; the modes use the same fit)
        self.disturbance = DisturbanceFit(self.filter_hz)
        # the hand's motion learned (control/hand_predictor.py), at the camera's frame period
        self._frame_period_s = 1.0 / cfg.camera.fps
        self.hand = HandPredictor(self._frame_period_s) if ff.hand_predictor else None
        # frames at the full level with the predictor ready, and per joint those it was used
        # in (the sim report's hand_predictor_used)
        self.hand_frames, self.hand_used = 0, [0, 0, 0]
        self.reset(np.radians(cfg.kinematics.home_deg))

    def set_params(self, ff) -> None:
        """Take new control.feedforward values (a FeedForwardConfig) while running: the
        estimator's window follows filter_hz from the next frame on; a new timing model from
        the operator becomes the guard's arm (and the estimator's starting point), at the
        level it runs, a divergence seen so far kept; the guard switched on starts at
        START_LEVEL; gains or the filter alone leave the guard as it is."""
        self.filter_hz = ff.filter_hz
        self.disturbance.filter_hz = ff.filter_hz
        self.latency_compensation = ff.latency_compensation
        self.actuation_delay_s = ff.actuation_delay_s
        self.correction_gain = ff.correction_gain
        self.estimate_timing = ff.estimate_timing
        if ff.hand_predictor != (self.hand is not None):
            self.hand = HandPredictor(self._frame_period_s) if ff.hand_predictor else None
        was_enabled, self.guard_enabled = self.guard_enabled, ff.guard
        model = TimingModel.of(ff)
        if model == self._ff_model:
            if ff.guard == was_enabled:
                return    # gains or the filter only: the guard's arm and its history stay
            model = self.config_model   # the guard toggled alone: the model running stays
        else:
            # a new timing from the operator (it replaces a plant file's per-servo model)
            self.config_model = self._ff_model = model
            self.estimator.latency_s, self.estimator.lag_s = ff.camera_latency_s, ff.servo_lag_s
            self.estimator.second_order = ff.servo_natural_hz is not None
        self._restart_estimate()
        if not ff.guard:
            self.guard = TrialGuard(self.FULL, model)
        elif not was_enabled:                       # switched on: as a new law starts
            self.guard = TrialGuard(self.START_LEVEL, model)
        else:
            # a new timing model from the operator: the arm's level stays, and so does what
            # the plant has shown (a divergence is the plant's, not the model's)
            diverged = self.guard.diverged
            self.guard = TrialGuard(self.guard.incumbent.level, model)
            self.guard.diverged = diverged
        self._apply_pending = True

    def set_timing_model(self, model: TimingModel) -> None:
        """Run ``model`` as the law's model of the loop (a plant file's per-servo fits, from
        the controller): measured on this plant, not guessed, so the guard starts afresh with
        it at the full level (and still steps down should the error blow up); the estimator
        starts from it, joint by joint. Measured on the plant box with the true per-servo
        model (docs/control.md, "Robustness"): starting at the rate level and trying up left
        the low-latency plants at rate, 0.84-0.95 deg instead of 0.42-0.46."""
        self.config_model = model
        est = self.estimator
        est.delays_s = [model.latency_s + j.delay_s for j in model.responses()]
        est.lags_s = [j.equivalent_lag_s for j in model.responses()]
        est.orders = [j.natural_hz is not None for j in model.responses()]
        self._restart_estimate()
        self.guard = TrialGuard(self.FULL, model)
        self._apply_pending = True

    def _restart_estimate(self) -> None:
        """A new starting model: an evaluation in progress (scored around the old one) and a
        move it proposed are dropped."""
        self._evaluation = None
        self.estimator._pending = [None] * 3

    def reset(self, q_cmd_rad: np.ndarray) -> None:
        self.disturbance.reset(q_cmd_rad)     # q*, its rate q_dot* (rad/s) and acceleration
        if self.hand is not None:
            self.hand.restart()               # (what it learned is the hand's: kept)
        self._t_last: float | None = None
        self.estimator.reset()
        self._evaluation = None
        self.guard.restart()
        self._apply_pending = True

    @property
    def level(self) -> int:
        return self.guard.arm.level

    @property
    def level_name(self) -> str:
        return self.LEVELS[self.level][0]

    def step(self, core, s, s_star, e, t_exp, t_now_s, dt_s):
        if self._apply_pending:
            self._apply_pending = False
            self.guard.arm.model.apply(core)
        # (3-vectors on Python floats from here on: numpy's per-call cost, 1-3 us, is more
        # than their arithmetic; the arrays are built once, in commit_floats)
        q_exp = core.servo.at_floats(t_exp)               # joints when the image was exposed
        dq_ls = core.gauss_newton_step(s, s_star, q_exp)
        lam = core.gain._value(float(np.abs(e).max()))
        d0, d1, d2 = dq_ls.tolist()
        if self.estimate_timing:
            self.estimator.observe(t_exp + core.camera_latency_s, (d0, d1, d2))
        # q* = the joint angles that would have cancelled the error at exposure time. It
        # moves only with the disturbance (our own motion cancels out through q_exp), so
        # its rate is q_dot* = -J^+ e_t, e_t = e_dot - J q_dot_servo (docs/control.md).
        q_star = [q_exp[0] - d0, q_exp[1] - d1, q_exp[2] - d2]
        gap = self._t_last is not None and t_exp - self._t_last > self.GAP_S
        if gap:
            # frames were missing (dropped, stale, a stalled host): q* jumped meanwhile with
            # the hand; fit afresh, and do not judge the arm by the catching up
            self.disturbance.clear()
            if self.hand is not None:
                self.hand.restart()
            self._t_last = None
        if self.guard_enabled:
            self._supervise(core, t_exp, d0 * d0 + d1 * d1 + d2 * d2, dt_s, gap)
        self._update_disturbance(q_star, t_exp)
        self._t_last = t_exp
        error_norm = math.sqrt(core.error_sq)           # (e e, computed by the core's check)
        if self.level == self.PROPORTIONAL:        # the guard's last resort
            q_dot = [-lam * d0, -lam * d1, -lam * d2]
            q_new, at_limit = core.integrate_floats(q_dot, dt_s)
            return core.commit_floats(q_new, q_dot, [0.0, 0.0, 0.0], at_limit, lam, error_norm,
                                      0.0)
        _, accel_factor, rate_factor, horizon_factor = self.LEVELS[self.level]
        # Predict q* to when this setpoint acts: exposure -> now (camera and measured
        # pipeline latency) -> actuation (transport and half a servo period), led by the
        # servo lag (a first-order lag follows r(t + lag) at r(t)). The firmware then
        # extrapolates the setpoint with the predicted rate until the next one arrives.
        # Per joint: each servo's own response and delay (servo_estimate.JointResponse).
        if self.latency_compensation:
            base = (t_now_s - t_exp) + self.actuation_delay_s
            lags, delays = core.servo.equivalent_lags_s, core.servo.joint_delays_s
            horizon = [horizon_factor * (base + lags[j] + delays[j]) for j in range(3)]
        else:
            horizon = [0.0, 0.0, 0.0]
        q_cmd = core.q_cmd.tolist()
        targets, rates = self._targets(core, horizon, dt_s, accel_factor, rate_factor, q_cmd)
        q_dot = [(targets[j] - q_cmd[j]) / dt_s for j in range(3)]
        q_new, at_limit = core.integrate_floats(q_dot, dt_s, q_cmd)
        return core.commit_floats(q_new, q_dot, rates, at_limit, lam, error_norm,
                                  (horizon[0] + horizon[1] + horizon[2]) / 3.0)

    # ------------------------------------------------------------------ robustness

    def commanded(self, t_act_s: float, q_rad, rate_rad_s) -> None:
        if self.estimate_timing:
            self.estimator.commanded(t_act_s, q_rad, rate_rad_s)

    def background(self, core, t_now_s: float) -> None:
        """Off the latency path (after the setpoint is written): re-estimate the loop's timing
        every ESTIMATE_PERIOD_S, one scoring pass of the evaluation per call (a whole one
        blocked the event loop ~12 ms here); the estimate is a proposal the guard may try.
        And the hand's predictor learns from the newest sample."""
        if self.hand is not None:
            self.hand.learn()
        if not self.estimate_timing:
            return
        if self._evaluation is None:
            if t_now_s - self._t_estimate < self.ESTIMATE_PERIOD_S \
                    or core.servo.period_grid is None:
                return
            self._t_estimate = t_now_s
            self._evaluation = self.estimator.evaluation(core.servo.period_grid,
                                                         core.servo.lead_s)
        if next(self._evaluation, False) is not None:
            self._evaluation = None          # its last step (whether the estimate moved)

    # Trials of the estimator's timing at the running level: measured on the plant box they
    # lost the view more often than they won (docs/control.md, "Robustness"); the estimate
    # only decides whether the full level may be tried (FULL_BAND), and is published.
    TRY_ESTIMATED_TIMING = False

    def _proposal(self) -> Optional["TimingModel"]:
        est = self.estimator
        if not self.TRY_ESTIMATED_TIMING or not self.estimate_timing or est.updates == 0:
            return None
        return TimingModel.per_joint(est.latency_s, est.joints())

    # The full level extrapolates with the acceleration over the whole horizon: measured on
    # the plant box (docs/control.md, "Robustness") it diverges on resonant servos and far
    # from the modelled timing, where the rate level holds on every plant. It is tried only
    # while the estimator confirms a first-order servo within this factor of the config's
    # latency and lag (or, with the estimate off, on the config's word).
    FULL_BAND = 1.5

    def _full_ok(self) -> bool:
        est = self.estimator
        if not self.estimate_timing:
            return True
        if not est.converged:
            return False
        if any(est.orders):             # a resonant servo on any joint: the full level rings
            return False
        cfg = self.config_model
        return all(1.0 / self.FULL_BAND <= a / b <= self.FULL_BAND
                   for a, b in ((est.latency_s, cfg.latency_s), (est.lag_s, cfg.lag_s)))

    def _supervise(self, core, t: float, err2: float, dt_s: float, gap: bool) -> None:
        before = self.guard.arm
        change = self.guard.step(t, err2, dt_s, gap, self._proposal(), self._full_ok())
        if change is None:
            return
        arm, why = change
        if arm.model != before.model:
            # The q* window's older samples were taken with the old latency: they wash out
            # within the window (1 / (2 filter_hz) s). Fitting afresh instead would leave the
            # first frames of a trial without a rate estimate, a transient that is no fault of
            # the arm being judged. (Nor does a level change touch the fit: q* is measured.)
            arm.model.apply(core)
        self.guard_event_count += 1
        self.guard_events.append((t, before.describe(self.LEVELS), arm.describe(self.LEVELS), why))
        del self.guard_events[:-self.MAX_EVENTS]
        log.info("feed-forward guard: %s -> %s (%s)", before.describe(self.LEVELS),
                 arm.describe(self.LEVELS), why)

    def _targets(self, core, horizon, dt_s: float, accel_factor: float,
                 rate_factor: float, q_cmd: Optional[list] = None) -> tuple[list, list]:
        """The setpoint and its extrapolation rate per joint
        (:func:`~gimbal_vbac.control.disturbance.predict_setpoint`): the previous setpoint
        carried on at its rate, the gap to the predicted q* closed at correction_gain (1/s).
        The lambda of the P law is not used: the gap is mostly servo ripple and prediction
        noise, not the disturbance."""
        beta = 1.0 - math.exp(-self.correction_gain * dt_s)
        value, rate, accel = self.disturbance.floats()
        hand = self.hand
        if hand is not None and accel_factor > 0.0 and hand.ready:
            # At the full level, where the learned predictor of the hand has been the better
            # one: the (rate, accel) for which the quadratic tail of predict_setpoint gives
            # its q* and rate at the horizon h: value + rate h + accel h^2 / 2 = q*_h and
            # rate + accel h = rate_h.
            use = hand.better(horizon)
            self.hand_frames += 1
            for j in range(3):
                self.hand_used[j] += use[j]
            if any(use):
                q_h, rate_h = hand.predict(horizon)
                # Within CLAMP_SIGMAS of the quadratic's scored error of it: a step in q*
                # (a bump, a tracker glitch) throws the learned predictor's large weights
                # further than the quadratic for a few frames, faster than its score notices.
                err = hand.quadratic_error(horizon)
                rate, accel = list(rate), list(accel)
                for j in range(3):
                    h = horizon[j]
                    if use[j] and h > 1e-4:
                        q_quad = value[j] + rate[j] * h + 0.5 * accel[j] * (h * h)
                        bound = self.CLAMP_SIGMAS * err[j]
                        q = min(max(q_h[j], q_quad - bound), q_quad + bound)
                        r_quad = rate[j] + accel[j] * h
                        r = min(max(rate_h[j], r_quad - bound / h), r_quad + bound / h)
                        acc = 2.0 * (value[j] + r * h - q) / (h * h)
                        rate[j], accel[j] = r - acc * h, acc
        return predict_setpoint(core.q_cmd.tolist() if q_cmd is None else q_cmd,
                                core.q_rate.tolist(), value, rate, accel,
                                horizon, dt_s, beta,
                                core.max_speed_list, core.tick_list, accel_factor, rate_factor)

    def _update_disturbance(self, q_star: np.ndarray, t_exp: float) -> None:
        """Estimate q*, its rate and acceleration at ``t_exp`` from the recent q* samples
        (:class:`~gimbal_vbac.control.disturbance.DisturbanceFit`)."""
        self.disturbance.update(q_star, t_exp)
        if self.hand is not None:
            self.hand.observe(q_star, t_exp, self.disturbance.floats())

class PidLaw:
    """Pan/tilt PID on the feature centroid (no roll), like hobby trackers."""

    name = "pid"

    def __init__(self, cfg: Config):
        self.pid = cfg.control.pid
        self.depth_m = cfg.control.depth_m
        self.reset(np.zeros(3))

    def reset(self, q_cmd_rad: np.ndarray) -> None:
        self._pid_int = np.zeros(2)
        self._pid_prev: np.ndarray | None = None

    def step(self, core, s, s_star, e, t_exp, t_now_s, dt_s):
        """Pan/tilt PID on the centroid error, in normalized coordinates (x right, y down).

        The PID asks for an image-plane rate of the centroid, u = -(kp e + ki int e + kd de/dt);
        pan and tilt rates that produce it come from the Jacobian, so the signs hold for any
        camera mount.
        """
        centroid_err = (s - s_star).mean(axis=0)            # (ex, ey), normalized
        p = self.pid
        self._pid_int += centroid_err * dt_s
        deriv = np.zeros(2) if self._pid_prev is None else (centroid_err - self._pid_prev) / dt_s
        self._pid_prev = centroid_err
        u = p.kp * centroid_err + p.ki * self._pid_int + p.kd * deriv   # 1/s, normalized
        # Map the wanted image-plane rate of the centroid to pan (q1) and tilt (q2) through
        # the 2x2 block of the point Jacobian at the desired centroid (roll stays put).
        c_star = s_star.mean(axis=0, keepdims=True)
        J = feature_jacobian(interaction_for("desired", c_star, c_star, self.depth_m),
                             core.wrist.cVe, ee_jacobian(core.q_cmd, core.wrist.L_m))
        q_dot = np.zeros(3)
        J2 = J[:, :2]
        if abs(np.linalg.det(J2)) > 1e-9:
            q_dot[:2] = np.linalg.solve(J2, -u)
        w = core.wrist
        q_new, at_limit = integrate_setpoint(core.q_cmd, q_dot, dt_s, w.lower_rad, w.upper_rad,
                                             w.max_speed_rad_s)
        return core.commit(q_new, q_dot, np.zeros(3), at_limit, float(p.kp),
                           float(np.linalg.norm(e)), 0.0)


_LAWS = {law.name: law for law in (ProportionalLaw, FeedforwardLaw, PidLaw)}


def make_law(cfg: Config) -> Law:
    """The law ``control.law`` names."""
    try:
        return _LAWS[cfg.control.law](cfg)
    except KeyError:
        raise ValueError(f"control.law: expected one of {', '.join(_LAWS)}, "
                         f"got {cfg.control.law!r}") from None
