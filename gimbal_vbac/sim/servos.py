"""Physics of the three simulated hobby servos: commanded pulse width -> true joint angle.

Each servo behaves as its :class:`~gimbal_vbac.sim.plant.ServoPlant` says (the nominal plant:
the ``sim.*`` keys; a random plant: a draw from the plant box). Per servo, in this order:

1. the commanded pulse (us) is clamped to [min_pulse_us, max_pulse_us] and rounded to the
   nearest multiple of ``sim.servo_quantum_us`` (the firmware's Timer1 resolution, 0.5 us);
2. deadband, as hobby servos behave: a new pulse within ``sim.servo_deadband_us`` (inclusive)
   of the pulse the servo is currently settling to does not move it -- the servo keeps
   settling to its old pulse. The comparison is against that settling pulse, not the last
   command, so small steps that add up beyond the deadband do move it (all at once);
3. the target angle is the settling pulse through the servo's *true* calibration: the
   config's, with the plant's scale error on us_per_deg and its centre offset (so a 0.5 us
   quantum is 0.05 deg at 10 us/deg); a dead time delays when a new target takes effect;
4. the horn follows the target:

   - first-order (``natural_hz`` None): a lag with time constant ``lag_s`` whose rate is
     saturated at ``rate_deg_s``, ``dq/dt = clip((q_target - q) / tau, -v_max, +v_max)``
     (tau = 0: pure rate limit), integrated in closed form (a constant-rate leg while
     saturated, then an exponential);
   - second-order: ``q'' = wn^2 (q_target - q) - 2 zeta wn q'`` with ``|q'| <= v_max``,
     integrated exactly (zero-order hold) on a fixed 0.5 ms grid of absolute time;

5. backlash: the joint (what the camera sees) stays within +-backlash/2 of the horn and
   moves only when the horn pushes it.

Either way the state after ``advance_to(t)`` does not depend on how the interval was split
into steps (the grid is absolute; the first-order path is closed-form).

Angles are radians, times seconds on the simulation clock, pulses microseconds.
"""

from __future__ import annotations

import bisect
import math
from collections import deque

import numpy as np

from ..config import Config
from ..link.units import angle_to_pulse_us, pulse_us_to_angle, servo_arrays
from ..control.servo_estimate import second_order_transition
from .plant import Plant, nominal_plant

__all__ = ["ServoPhysics", "lag_rate_limited"]


def lag_rate_limited(q0: np.ndarray, target: np.ndarray, tau_s: float, v_max: np.ndarray,
                     dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact solution of dq/dt = clip((target - q)/tau, +-v_max) after dt_s.

    q0, target: (3,) rad; v_max: (3,) rad/s (> 0). Returns (q, q_dot) at dt_s.
    """
    q0 = np.asarray(q0, float)
    e0 = np.asarray(target, float) - q0
    mag = np.abs(e0)
    sgn = np.sign(e0)
    v_max = np.asarray(v_max, float)
    if dt_s <= 0:
        qd = np.clip(e0 / tau_s, -v_max, v_max) if tau_s > 0 else sgn * v_max * (mag > 0)
        return q0.copy(), qd
    if tau_s <= 0:
        step = np.minimum(mag, v_max * dt_s)
        moving = mag > v_max * dt_s
        return q0 + sgn * step, sgn * v_max * moving
    # Saturated while |e| > v_max * tau: |e| decreases linearly at v_max.
    e_sat = v_max * tau_s
    t_lin = np.maximum(mag - e_sat, 0.0) / v_max
    in_lin = dt_s < t_lin
    e_lin_end = np.where(in_lin, mag - v_max * dt_s, np.minimum(mag, e_sat))
    t_exp = np.maximum(dt_s - t_lin, 0.0)
    e_mag = np.where(in_lin, e_lin_end, e_lin_end * np.exp(-t_exp / tau_s))
    q = q0 + sgn * (mag - e_mag)
    qd = sgn * np.where(in_lin, v_max, e_mag / tau_s)
    return q, qd


class ServoPhysics:
    """Three servos driven by pulse commands; deterministic in time.

    ``cfg``: the whole config (servos, sim.servo_quantum_us, kinematics.home_deg for the
    initial angles); ``plant``: the true servos (default: the nominal plant of cfg).
    ``t_s``: the model's current time. ``pulse_us`` is the pulse each servo settles to
    (after clamping, quantisation and the deadband), ``commanded_us`` the last command
    (clamped, quantised).
    """

    # Past states kept for q_at() of recent past times (the camera asks for the joints at a
    # frame's exposure when it delivers the frame, up to the camera latency later): the
    # closed-form path keeps (t, q, target) at every step and command, from which any past
    # instant follows exactly; the general path keeps its state at every grid point (0.25 s).
    HISTORY = 512
    GRID_HISTORY = 512
    GRID_S = 0.0005  # integration grid of the general path (absolute time), s

    def __init__(self, cfg: Config, t0_s: float = 0.0, q0_rad: np.ndarray | None = None,
                 plant: Plant | None = None):
        servos = (plant if plant is not None else nominal_plant(cfg)).servos
        self.cal = servo_arrays(cfg.servos)
        # the true calibration: the pulse -> angle map of the real servos
        self.true_cal = dict(self.cal)
        self.true_cal["us_per_deg"] = self.cal["us_per_deg"] * np.array([s.scale for s in servos])
        self.true_cal["center_pulse_us"] = self.cal["center_pulse_us"] + \
            np.array([s.centre_offset_us for s in servos])
        self.quantum_us = float(cfg.sim.servo_quantum_us)
        self.deadband_us = np.array([s.deadband_us for s in servos])
        self.v_max = np.radians([s.rate_deg_s for s in servos])
        self.tau_s = float(servos[0].lag_s)
        # The closed-form path: every servo first-order with one lag, no play, no dead time
        # (the nominal plant). Else the general path, on a grid of absolute time.
        self.closed_form = all(s.natural_hz is None and s.lag_s == self.tau_s
                               and s.backlash_deg == 0 and s.dead_time_s == 0 for s in servos)
        self._servo_plants = servos
        self._grid = [_GridServo(s, math.radians(s.rate_deg_s), self.GRID_S) for s in servos]
        self.dead_time_s = [s.dead_time_s for s in servos]
        q0 = np.radians(cfg.kinematics.home_deg) if q0_rad is None else np.asarray(q0_rad, float)
        self.t_s = float(t0_s)
        self._q = q0.astype(float).copy()          # the joints (after the play), rad
        self._qd = np.zeros(3)
        self.pulse_us = self.quantize(angle_to_pulse_us(self._q, self.true_cal)[0])
        self.commanded_us = self.pulse_us.copy()
        self._target = pulse_us_to_angle(self.pulse_us, self.true_cal)
        # general path: the state at the last grid point (horn, rate, joint, target per servo)
        self._g_t = self.t_s
        self._g_origin = self.t_s                  # the grid: origin + k GRID_S, k integer
        self._g = [[float(q), 0.0, float(q), float(tg)] for q, tg in zip(self._q, self._target)]
        self._pending: deque[tuple[float, int, float]] = deque()   # (t_effective, servo, target)
        # (t, q, target in effect from t on): the closed-form path's past
        self._hist: deque[tuple[float, np.ndarray, np.ndarray]] = deque(maxlen=self.HISTORY)
        self._hist.append((self.t_s, self._q.copy(), self._target.copy()))
        # (t, joints) at each grid point of the general path
        self._grid_hist: deque[tuple[float, tuple]] = deque(maxlen=self.GRID_HISTORY)

    # ------------------------------------------------------------------ commands
    def quantize(self, pulse_us) -> np.ndarray:
        """Clamp to each servo's pulse range and round to the pulse quantum (us)."""
        p = np.clip(np.asarray(pulse_us, float), self.cal["min_pulse_us"], self.cal["max_pulse_us"])
        if self.quantum_us > 0:
            p = np.round(p / self.quantum_us) * self.quantum_us
        return p

    def command(self, pulse_us) -> None:
        """New pulse widths (us, (3,)), effective from the current time ``t_s`` on (after the
        plant's dead time)."""
        p = np.asarray(pulse_us, float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"pulse_us must be 3 finite numbers, got {pulse_us!r}")
        self.commanded_us = self.quantize(p)
        # Deadband: a change within deadband_us of the settling pulse does not move the servo
        # (1e-9 us: quantised pulses are exact binary fractions, the band is inclusive).
        moves = np.abs(self.commanded_us - self.pulse_us) > self.deadband_us + 1e-9
        self.pulse_us = np.where(moves, self.commanded_us, self.pulse_us)
        self._target = pulse_us_to_angle(self.pulse_us, self.true_cal)
        if self.closed_form:
            _, self._qd = lag_rate_limited(self._q, self._target, self.tau_s, self.v_max, 0.0)
            if self._hist and self._hist[-1][0] == self.t_s:
                self._hist.pop()
            self._hist.append((self.t_s, self._q.copy(), self._target.copy()))
        else:
            for i, tg in enumerate(self._target.tolist()):
                # in order of taking effect: the servos' dead times differ, and a later entry
                # must not wait behind an earlier one of a slower servo
                bisect.insort(self._pending, (self.t_s + self.dead_time_s[i], i, tg))

    def command_angles(self, q_rad) -> None:
        """Convenience: command the pulses that correspond to joint angles q_rad (rad) through
        the config's calibration (what the firmware would send)."""
        self.command(angle_to_pulse_us(np.asarray(q_rad, float), self.cal)[0])

    # ------------------------------------------------------------------ time
    def step(self, dt_s: float) -> np.ndarray:
        """Advance by dt_s >= 0; returns the true angles (rad)."""
        if dt_s < 0 or not math.isfinite(dt_s):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")
        if dt_s > 0:
            if self.closed_form:
                self._q, self._qd = lag_rate_limited(self._q, self._target, self.tau_s,
                                                     self.v_max, dt_s)
                self.t_s += dt_s
            else:
                self._integrate_to(self.t_s + dt_s)
            self._hist.append((self.t_s, self._q.copy(), self._target.copy()))
        return self._q.copy()

    def _integrate_to(self, t_end: float, record: bool = True) -> None:
        """General path: whole grid steps up to t_end, then the state at t_end from the last
        grid point (not stored: the grid alone carries the state, so splitting is exact).
        ``record``: keep each grid point's joints for q_at() of past times."""
        h = self.GRID_S
        pending = self._pending
        while self._g_t + h <= t_end + 1e-9:
            # (1e-9 s: a command at a period start that is a grid point takes effect there)
            while pending and pending[0][0] <= self._g_t + 1e-9:
                _, i, tg = pending.popleft()
                self._g[i][3] = tg
            for gs, st in zip(self._grid, self._g):
                st[0], st[1], st[2] = gs.step(st[0], st[1], st[2], st[3], h)
            # the grid time from its integer index: a running sum of 0.5 ms steps drifts by
            # more than the tolerance above after ~10^4 steps (a target then acted a grid step
            # late, 0.5 ms, at random)
            self._g_t = self._g_origin + round((self._g_t + h - self._g_origin) / h) * h
            if record:
                self._grid_hist.append((self._g_t, (self._g[0][2], self._g[1][2], self._g[2][2])))
        self.t_s = t_end
        # targets due at the last grid point act on the partial step too (the next whole
        # step would start from them: the state between grid points is on its trajectory)
        while pending and pending[0][0] <= self._g_t + 1e-9:
            _, i, tg = pending.popleft()
            self._g[i][3] = tg
        dt = t_end - self._g_t
        q, qd = [], []
        for gs, st in zip(self._grid, self._g):
            horn, v, joint = gs.step(st[0], st[1], st[2], st[3], dt) if dt > 1e-12 else st[:3]
            q.append(joint)
            qd.append(v)
        self._q, self._qd = np.array(q), np.array(qd)

    def advance_to(self, t_s: float) -> np.ndarray:
        """Advance to time t_s (no-op if t_s <= current time); returns the angles (rad)."""
        return self.step(max(0.0, t_s - self.t_s))

    @property
    def q_rad(self) -> np.ndarray:
        """True joint angles now (rad, (3,))."""
        return self._q.copy()

    @property
    def q_dot_rad_s(self) -> np.ndarray:
        """True joint rates now (rad/s, (3,))."""
        return self._qd.copy()

    @property
    def target_rad(self) -> np.ndarray:
        """Angles the servos are heading for (after clamping and quantisation), rad."""
        return self._target.copy()

    def q_at(self, t_s: float) -> np.ndarray:
        """True angles at time t_s (rad, (3,)): predicted under the current command for
        t_s >= now; for past times exact (closed-form path: the lag from the last state kept
        before t_s, under the target then in effect) or interpolated over one 0.5 ms grid step
        (general path), back to the history's start (then its oldest state)."""
        if t_s >= self.t_s:
            if self.closed_form:
                return lag_rate_limited(self._q, self._target, self.tau_s, self.v_max,
                                        t_s - self.t_s)[0]
            return self._predict(t_s)
        if self.closed_form:
            hist = self._hist
            if t_s <= hist[0][0]:
                return hist[0][1].copy()
            i = bisect.bisect_right([h[0] for h in hist], t_s) - 1    # t_i <= t_s < t_i+1
            t_i, q_i, target_i = hist[i]
            return lag_rate_limited(q_i, target_i, self.tau_s, self.v_max, t_s - t_i)[0]
        # general path: the grid points, and the current state after the last one
        pts = self._grid_hist
        if not pts or t_s <= pts[0][0]:
            return np.array(pts[0][1]) if pts else self._q.copy()
        if t_s >= pts[-1][0]:
            ta, qa = pts[-1][0], np.array(pts[-1][1])
            tb, qb = self.t_s, self._q
        else:
            i = bisect.bisect_right([p[0] for p in pts], t_s)       # t_i-1 <= t_s < t_i
            (ta, qa), (tb, qb) = pts[i - 1], pts[i]
            qa, qb = np.array(qa), np.array(qb)
        w = (t_s - ta) / (tb - ta) if tb > ta else 1.0
        return qa + w * (qb - qa)

    def _predict(self, t_s: float) -> np.ndarray:
        """The general path run forward to t_s on a copy of its state."""
        saved = ([list(st) for st in self._g], self._g_t, deque(self._pending), self.t_s,
                 self._q, self._qd)
        try:
            self._integrate_to(t_s, record=False)
            return self._q.copy()
        finally:
            self._g, self._g_t, self._pending, self.t_s, self._q, self._qd = saved


class _GridServo:
    """One servo of the general path: horn dynamics (first- or second-order, rate-limited)
    and backlash, stepped by h seconds on Python floats (three servos, ~40 steps a frame:
    numpy's per-call cost would exceed the arithmetic)."""

    def __init__(self, plant, v_max: float, h: float):
        self.v_max = v_max
        self.half_play = 0.5 * math.radians(plant.backlash_deg)
        self.second_order = plant.natural_hz is not None
        if self.second_order:
            self.wn = 2.0 * math.pi * plant.natural_hz
            self.zeta = plant.damping
            self._phi_h = h
            self._phi = second_order_transition(self.wn, self.zeta, h)
        else:
            self.tau = plant.lag_s

    def step(self, horn: float, v: float, joint: float, target: float,
             h: float) -> tuple[float, float, float]:
        e = horn - target
        if self.second_order:
            phi = self._phi if h == self._phi_h else second_order_transition(self.wn, self.zeta, h)
            e1 = phi[0] * e + phi[1] * v
            v1 = phi[2] * e + phi[3] * v
            if abs(v1) > self.v_max:
                # saturated: the horn moves at the limit (the linear update would exceed it)
                v1 = math.copysign(self.v_max, v1)
                e1 = e + 0.5 * (v + v1) * h
        else:
            a = math.exp(-h / self.tau) if self.tau > 0 else 0.0
            e1 = e * a
            step = e1 - e
            if abs(step) > self.v_max * h:
                e1 = e + math.copysign(self.v_max * h, step)
            v1 = (e1 - e) / h if h > 0 else 0.0
        horn1 = target + e1
        # backlash: the joint moves only when the horn pushes it
        joint1 = min(max(joint, horn1 - self.half_play), horn1 + self.half_play)
        return horn1, v1, joint1
