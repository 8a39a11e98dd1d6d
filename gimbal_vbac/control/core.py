"""Control core: from matched features (s, s*) to the next joint setpoint (pure, no I/O).

:class:`ControlCore` holds what every law shares (the last setpoint, the host's servo
estimate, the wrist, the adaptive gain) and runs the law ``control.law`` names
(:mod:`gimbal_vbac.control.laws`, one class each) behind one :meth:`ControlCore.step`.

Conventions: joint angles q in rad (q1 yaw, q2 pitch, q3 roll), rates in rad/s; features in
normalized image coordinates (x = X/Z, y = Y/Z, camera frame), e = s - s* (current minus
desired), stacked (x0, y0, x1, y1, ...). Times in seconds on the controller clock.

Where are the servos? Hobby servos report nothing back, so the joint angles used by the
Jacobian and by the feed-forward come from a host-side model of the actuation
(:class:`~gimbal_vbac.control.servo_estimate.ServoEstimate`).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..config import Config
from .ibvs import (AdaptiveGain, damped_ls_step_eje, integrate_setpoint_floats,
                   integrate_setpoint_unchecked, ls_workspace, twist_map)
from .kinematics import ee_jacobian_rows
from .laws import Law, make_law
from .output import ControlOutput
from .servo_estimate import ServoEstimate
from .wrist import Wrist

__all__ = ["ControlCore", "ControlOutput", "rotation_error_deg"]


class ControlCore:
    """One instance per controller. Call :meth:`reset` at lock, :meth:`step` per frame."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        c = cfg.control
        self.law_impl: Law = make_law(cfg)
        self.law = self.law_impl.name
        self.set_gains(c.gain.lambda0, c.gain.lambda_inf, c.gain.slope)
        self.damping = c.damping
        self.interaction = c.interaction
        self.depth_m = c.depth_m
        self.wrist = Wrist(cfg)
        self.camera_latency_s = c.feedforward.camera_latency_s
        # one firmware tick (0.5 us of pulse, PROTOCOL.md section 3) as a joint angle, rad;
        # per joint as Python floats for the laws' scalar tails
        self.tick_list = np.radians([0.5 / s.us_per_deg for s in cfg.servos]).tolist()
        self.max_speed_list = self.wrist.max_speed_rad_s.tolist()
        self.lower_list = self.wrist.lower_rad.tolist()
        self.upper_list = self.wrist.upper_rad.tolist()
        self.servo = ServoEstimate(self.wrist.home_rad, 0.0, delay_s=c.feedforward.actuation_delay_s,
                                   lag_s=c.feedforward.servo_lag_s,
                                   natural_hz=c.feedforward.servo_natural_hz,
                                   damping=c.feedforward.servo_damping)
        self._ls_work = ls_workspace(0)              # scratch of damped_ls_step
        self._tmap_key: tuple | None = None          # (1/Z, cVe) of the cached twist map
        self.reset(self.wrist.home_rad, 0.0)

    # ---------------------------------------------------------------- state

    def set_gains(self, lambda0: float, lambda_inf: float, slope: float) -> None:
        self.gain = AdaptiveGain(lambda0, lambda_inf, slope)
        self.gains = (float(lambda0), float(lambda_inf), float(slope))

    def reset(self, q_cmd_rad: np.ndarray, t_s: float) -> None:
        """Start servoing from setpoint ``q_cmd_rad`` (at lock, after a fault, after homing)."""
        self.q_cmd = np.array(q_cmd_rad, dtype=float)   # setpoint last produced (rad)
        self._reset_play(self.q_cmd)
        self.q_rate = np.zeros(3)                          # extrapolation rate sent with it (rad/s)
        self.servo.reset(self.q_cmd, t_s)
        self.law_impl.reset(self.q_cmd)

    def handover(self, q_cmd_rad: np.ndarray, q_rate_rad_s: np.ndarray, t_s: float,
                 disturbance=None, offset=None) -> None:
        """A mode hands the setpoint back while the servos may be moving (docs/modes.md):
        unlike :meth:`reset` the servo estimate keeps the setpoints sent (they are what the
        servos follow) and the setpoint keeps its rate; the law starts afresh, but carries on
        the mode's disturbance estimate (a
        :class:`~gimbal_vbac.control.disturbance.DisturbanceFit`, shifted by ``offset`` rad
        into the law's terms) when it has one and is given one."""
        self.q_cmd = np.array(q_cmd_rad, dtype=float)
        self.q_rate = np.array(q_rate_rad_s, dtype=float)
        # the servos are moving: the horn keeps its lead through the play (a reset of it
        # here stepped the horn back half the play just as the hold law took over)
        self._lead_through_play(self.q_cmd.tolist())
        self.law_impl.reset(self.q_cmd)
        fit = getattr(self.law_impl, "disturbance", None)
        if fit is not None and disturbance is not None and disturbance.t_s is not None:
            fit.continue_from(disturbance, np.zeros(3) if offset is None else offset)

    def commanded(self, t_write_s: float, q_rad=None, rate_rad_s=None) -> None:
        """The current setpoint -- or ``q_rad`` and ``rate_rad_s``, what was sent, when the
        core may have moved on since it was computed -- was written to the link at
        ``t_write_s`` (feeds the servo model)."""
        t_act = self.servo.command(t_write_s, self.q_sent if q_rad is None else q_rad,
                                   self.q_rate if rate_rad_s is None else rate_rad_s)
        hook = getattr(self.law_impl, "commanded", None)
        if hook is not None:
            _, q, rate, _ = self.servo.last_command   # the floats the servo model keeps
            if self.servo._half_play is not None:
                # the estimator models the joints without play (the core takes it up): it
                # replays where the joint is sent, the horn's target less its lead
                q = tuple(x - lead for x, lead in zip(q, self._play_lead))
            hook(t_act, q, rate)

    def background(self, t_now_s: float) -> None:
        """Work off the latency path, after the setpoint is written (the law's estimators)."""
        hook = getattr(self.law_impl, "background", None)
        if hook is not None:
            hook(self, t_now_s)

    def set_timing_model(self, model) -> None:
        """The loop's timing as measured (a :class:`~gimbal_vbac.control.guard.TimingModel`,
        per servo from a plant file): the servo estimate runs it, and the law, when it models
        the loop."""
        model.apply(self)
        hook = getattr(self.law_impl, "set_timing_model", None)
        if hook is not None:
            hook(model)

    def loop_estimate(self):
        """The law's online estimate of the loop timing, as ``(LoopEstimate, converged)``
        (control/loop_estimate.py), or None for a law that does not estimate it."""
        law = self.law_impl
        est = getattr(law, "estimator", None)
        if est is None or not getattr(law, "estimate_timing", False):
            return None
        return est.estimate(), bool(est.converged)

    def adopt(self, out: ControlOutput) -> ControlOutput:
        """A mode produced this setpoint (where the joints should be): keep it (continuity of
        the setpoint and of the servo estimate when the hold law takes over again). With
        play, what is sent is the horn's target, led through the play as the hold law's."""
        self.q_cmd = np.array(out.q_cmd_rad, float)
        self.q_rate = np.array(out.q_rate_rad_s, float)
        self._lead_through_play(self.q_cmd.tolist())
        if self.servo._half_play is None:
            return out
        return replace(out, q_cmd_rad=self.q_sent.copy())

    def adopt_sent(self, out: ControlOutput) -> ControlOutput:
        """This output, a limit on what is sent (the resume limiter after a fault: it limits
        the horn's target from where the servos hold, :attr:`q_sent`), goes out as it is; the
        law's setpoint becomes the joint's end of it (the horn's target less the play it
        leads by), the play's state carries on."""
        self.q_sent = np.array(out.q_cmd_rad, float)
        if self.servo._half_play is None:
            self.q_cmd = self.q_sent
        else:
            self.q_cmd = self.q_sent - np.array(self._play_lead)
            # the play's reference follows the setpoint taken, not the law's unlimited one
            # (or the law's next setpoint from the limited one could flip the direction)
            for j in range(3):
                if self._play_dir[j] > 0:
                    self._play_ref[j] = min(self._play_ref[j], float(self.q_cmd[j]))
                elif self._play_dir[j] < 0:
                    self._play_ref[j] = max(self._play_ref[j], float(self.q_cmd[j]))
        self.q_rate = np.array(out.q_rate_rad_s, float)
        return out

    # ---------------------------------------------------------------- per frame

    def step(self, s: np.ndarray, s_star: np.ndarray, t_capture_s: float, t_now_s: float,
             dt_s: float) -> ControlOutput:
        """One control step of the configured law.

        s, s_star: (N, 2) normalized coordinates of matched features (N >= 3).
        t_capture_s: capture stamp of the frame; the exposure happened ``camera_latency_s``
        earlier. t_now_s: now (when the setpoint will be written). dt_s: frame period used to
        integrate the rate (time since the previous processed frame).
        """
        s = np.asarray(s, float)
        s_star = np.asarray(s_star, float)
        if s.shape != s_star.shape or s.ndim != 2 or s.shape[1] != 2 or s.shape[0] < 3:
            raise ValueError(f"s and s_star must both be (N>=3, 2), got {s.shape} and {s_star.shape}")
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s must be a finite time > 0 s, got {dt_s}")
        e = (s - s_star).reshape(-1)
        # e e finite means every e is, and so s and s*: inf - inf and anything with a nan are
        # nan, a lone inf stays inf (one call instead of four; an overflow of e e falls back
        # to the elementwise test).
        ee = float(e @ e)
        if not math.isfinite(ee) and not (np.isfinite(s).all() and np.isfinite(s_star).all()):
            raise ValueError("s and s_star must be finite")
        self.error_sq = ee              # e e of this step (the laws' error norm reads it)
        # Inputs are checked once here; the per-frame maths of the laws calls the unchecked
        # kernels of ibvs/kinematics (the checked functions validate each argument, ~25 % of
        # a step).
        t_exp = t_capture_s - self.camera_latency_s
        self.servo.advance_to(t_now_s)
        return self.law_impl.step(self, s, s_star, e, t_exp, t_now_s, dt_s)

    # ---------------------------------------------------------------- for the laws

    def gauss_newton_step(self, s: np.ndarray, s_star: np.ndarray, q_rad) -> np.ndarray:
        """J^+ e (rad) for J = L_hat cVe eJe(q), without forming J (ibvs.damped_ls_step).
        q_rad: (3,) array or 3 floats."""
        q1, q2, q3 = q_rad.tolist() if isinstance(q_rad, np.ndarray) else q_rad
        if self._ls_work.n != s.shape[0]:
            self._ls_work = ls_workspace(s.shape[0])
        inv_z, cVe = 1.0 / self.depth_m, self.wrist.cVe
        key = self._tmap_key
        if key is None or key[0] != inv_z or key[1] is not cVe:
            self._tmap_key, self._tmap = (inv_z, cVe), twist_map(inv_z, cVe)
        return damped_ls_step_eje(s, s_star, self.interaction, inv_z, self._tmap, cVe,
                                  ee_jacobian_rows(q1, q2, q3, self.wrist.L_m), self.damping,
                                  self._ls_work)

    def integrate(self, q_dot_rad_s: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """q_cmd + q_dot dt, clamped to the joint limits and the servo speeds."""
        w = self.wrist
        return integrate_setpoint_unchecked(self.q_cmd, q_dot_rad_s, dt_s, w.lower_rad,
                                            w.upper_rad, w.max_speed_rad_s)

    def integrate_floats(self, q_dot_rad_s: list, dt_s: float,
                         q_cmd: list | None = None) -> tuple[list, list]:
        """:meth:`integrate` on lists of 3 floats (ibvs.integrate_setpoint_floats); q_cmd:
        the setpoint as floats when the caller has them."""
        return integrate_setpoint_floats(self.q_cmd.tolist() if q_cmd is None else q_cmd,
                                         q_dot_rad_s, dt_s, self.lower_list, self.upper_list,
                                         self.max_speed_list)

    def commit_floats(self, q_new: list, q_dot: list, q_rate: list, at_limit: list,
                      gain: float, error_norm: float, horizon_s: float) -> ControlOutput:
        """:meth:`commit` from lists of 3 floats (and bools): the arrays built once here."""
        q_rate = [0.0 if lim else r for r, lim in zip(q_rate, at_limit)]
        self.q_cmd = np.array(q_new)
        self.q_rate = np.array(q_rate)
        self._lead_through_play(q_new)
        return ControlOutput(np.array(self.q_sent), np.array(q_dot), np.array(q_rate),
                             np.array(at_limit), float(gain), error_norm, horizon_s)

    def commit(self, q_new: np.ndarray, q_dot: np.ndarray, q_rate: np.ndarray,
               at_limit: np.ndarray, gain: float, error_norm: float,
               horizon_s: float) -> ControlOutput:
        """The law's setpoint becomes the core's (no extrapolation at a joint limit)."""
        self.q_cmd = q_new
        self.q_rate = np.where(at_limit, 0.0, q_rate)
        self._lead_through_play(q_new.tolist())
        return ControlOutput(self.q_sent.copy(), q_dot, self.q_rate.copy(), at_limit,
                             float(gain), error_norm, horizon_s)

    def hold(self) -> ControlOutput:
        """No usable measurement: keep the last setpoint (RECOVER, FAULT)."""
        self.q_rate = np.zeros(3)
        w = self.wrist
        return ControlOutput(self.q_sent.copy(), np.zeros(3), np.zeros(3),
                             (self.q_cmd <= w.lower_rad) | (self.q_cmd >= w.upper_rad), 0.0,
                             math.nan, 0.0)

    # ---------------------------------------------------------------- backlash

    # The law's setpoint is where the joint (the camera) should be. With play between a
    # servo's horn and the camera stage (JointResponse.backlash_rad: a plant file's fit), the
    # joint moves only while the horn pushes it: the horn is sent half the play ahead in the
    # direction of motion, so a reversal takes up the play at once instead of standing still
    # for it (the servo model, ServoEstimate, follows the joint through the same play). The
    # direction flips only once the setpoint has come back PLAY_HYSTERESIS of the play from
    # its furthest point: measurement noise at rest must not throw the horn across the gap
    # every frame. q_sent: what goes to the firmware.

    PLAY_HYSTERESIS = 0.25

    def _reset_play(self, q: np.ndarray) -> None:
        self._play_dir = [0, 0, 0]              # -1, 0 (not moved yet), +1 per joint
        self._play_ref = q.tolist()             # the setpoint's furthest point since a flip
        self._play_lead = [0.0, 0.0, 0.0]       # q_sent - q_cmd (rad), the horn's lead
        self.q_sent = q                         # (the same array while there is no play)

    def _lead_through_play(self, q_list: list) -> None:
        """q_sent for the setpoint q_cmd (q_list: its 3 floats): q_cmd itself without play,
        else the horn's target led through it."""
        self.q_sent = self.q_cmd if self.servo._half_play is None else \
            self._through_play(q_list)

    def _through_play(self, q_new: list) -> np.ndarray:
        half = self.servo._half_play
        out = []
        lead = self._play_lead
        for j in range(3):
            q, h = q_new[j], half[j]
            d, ref = self._play_dir[j], self._play_ref[j]
            eps = self.PLAY_HYSTERESIS * 2.0 * h
            if d > 0 and q > ref or d < 0 and q < ref:
                ref = q                          # further on in the current direction
            elif d >= 0 and q < ref - eps:
                d, ref = -1, q                   # (d 0: not moved yet, from where it rests)
            elif d <= 0 and q > ref + eps:
                d, ref = 1, q
            self._play_dir[j], self._play_ref[j] = d, ref
            horn = min(max(q + d * h, self.lower_list[j]), self.upper_list[j])
            lead[j] = horn - q
            out.append(horn)
        return np.array(out)


def rotation_error_deg(H_cur_to_ref: np.ndarray, K: np.ndarray) -> float:
    """Pointing error estimate (deg) from a pixel homography current -> reference.

    For a camera that only rotates, H = K R K^-1; the rotation is recovered as the closest
    rotation matrix to K^-1 H K scaled to unit determinant.
    """
    M = np.linalg.solve(K, H_cur_to_ref @ K)
    d = np.linalg.det(M)
    if not np.isfinite(d) or abs(d) < 1e-12:
        return math.nan
    M = M / np.cbrt(d)
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        return math.nan
    c = max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))
    return math.degrees(math.acos(c))
