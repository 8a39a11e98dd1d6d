"""The disturbance estimate of the feed-forward law, as a piece the hold law and the modes share.

The hold law (:class:`~gimbal_vbac.control.laws.FeedforwardLaw`, docs/control.md) measures
each frame q* = q_hat(t_exp) - J^+ e: the joint angles that would have cancelled the image
error when the frame was exposed. q* moves only with the disturbance (the hand), since our
own motion cancels through q_hat. :class:`DisturbanceFit` fits q*, its rate and acceleration
with a least-squares quadratic over a short window; :func:`predict_setpoint` predicts it over
the loop's latency and moves the setpoint toward it.

A mode changes the view on purpose (a slew, centring a target, DCT servoing to a reference),
so its q* moves with its own plan as well: :class:`PlanFollower` separates the two. Against
the plan's desired features at the exposure time,

    q*_mode = q_hat(t_exp) - J^+ (s - s*_plan(t_exp)),

and the plan's own motion in joint space, p(t) (accumulated from J^+ (s*_plan(t_k) -
s*_plan(t_k-1)) frame by frame), is taken out: d = q*_mode - p is the disturbance alone,
fitted by the same :class:`DisturbanceFit` and predicted like the hold law's, and the plan's
known future is added back, so the setpoint follows the plan *in the world frame* (docs/modes.md,
"The modes in the hand").

Conventions: joint angles rad (q1 yaw, q2 pitch, q3 roll), rates rad/s, times s on the
controller clock. Pure: arrays and floats in and out.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from ..config import Config

__all__ = ["SampleWindow", "DisturbanceFit", "fit_polynomial", "predict_setpoint", "LoopTiming",
           "PlanFollower"]


class SampleWindow:
    """Time-stamped samples (t, x) of a sliding window, oldest first.

    Kept as Python floats, ``times`` and ``rows`` (deques of floats and of dim-tuples): the
    disturbance fit (:func:`fit_polynomial`) reads them as floats every frame, and a
    preallocated array buffer cost it ~10 numpy calls a frame (writes, views, ``tolist``).
    ``t`` (n,) and ``q`` (n, dim) build arrays for other readers. ``capacity`` is accepted
    for the callers of the former buffer; the deques grow as needed."""

    def __init__(self, dim: int, capacity: int = 64):
        self.dim = int(dim)
        self.times: deque[float] = deque()
        self.rows: deque[tuple] = deque()

    def __len__(self) -> int:
        return len(self.times)

    @property
    def t(self) -> np.ndarray:
        return np.array(self.times, dtype=float)

    @property
    def q(self) -> np.ndarray:
        return np.array(self.rows, dtype=float).reshape(-1, self.dim)

    def append(self, t: float, x) -> None:
        """Add sample x (an array or dim floats) at t."""
        self.times.append(float(t))
        self.rows.append(tuple(x.tolist()) if isinstance(x, np.ndarray) else tuple(map(float, x)))

    def drop_before(self, t_min: float, keep: int) -> None:
        """Drop samples older than ``t_min``, but keep at least the newest ``keep``."""
        times = self.times
        while len(times) > keep and times[0] < t_min:
            times.popleft()
            self.rows.popleft()


class DisturbanceFit:
    """q*, its rate and its acceleration at the newest sample, from the recent q* samples.

    A least-squares quadratic over a sliding window (Savitzky-Golay on uneven times): unlike a
    recursive low-pass it has no lag for signals up to quadratic in time, and its noise
    rejection is set by the window length, 1 / (2 filter_hz) seconds (>= 4 frames). After
    :meth:`update`: ``value`` (rad), ``rate`` (rad/s), ``accel`` (rad/s^2), each (dim,), at the
    sample's time ``t_s``.
    """

    def __init__(self, filter_hz: float, dim: int = 3):
        self.filter_hz = float(filter_hz)
        self.dim = int(dim)
        self.reset(np.zeros(self.dim))

    def reset(self, x0: np.ndarray) -> None:
        """Start afresh at ``x0`` (no samples, no motion, no noise estimate)."""
        zeros = [0.0] * self.dim
        self._set(np.asarray(x0, dtype=float).reshape(self.dim).tolist(), zeros, zeros)
        self.window = SampleWindow(self.dim)
        self._var: list | None = None               # q* measurement noise (rad^2)
        self.t_s: float | None = None               # time of the newest sample

    # value, rate and accel are kept as lists of floats (what the hold law's setpoint tail
    # reads every frame: floats()) and built into arrays only when asked for.

    def _set(self, value: list, rate: list, accel: list) -> None:
        self._floats = (value, rate, accel)
        self._arrays: list = [None, None, None]

    def floats(self) -> tuple[list, list, list]:
        """(value, rate, accel) as lists of dim floats (rad, rad/s, rad/s^2)."""
        return self._floats

    def _array(self, i: int) -> np.ndarray:
        a = self._arrays[i]
        if a is None:
            a = self._arrays[i] = np.array(self._floats[i])
        return a

    def _replace(self, i: int, x) -> None:
        f = list(self._floats)
        f[i] = np.asarray(x, dtype=float).reshape(self.dim).tolist()
        self._set(*f)

    @property
    def value(self) -> np.ndarray:
        """q* at the newest sample's time (rad), (dim,)."""
        return self._array(0)

    @value.setter
    def value(self, x) -> None:
        self._replace(0, x)

    @property
    def rate(self) -> np.ndarray:
        """The filtered rate of q* (rad/s), (dim,)."""
        return self._array(1)

    @rate.setter
    def rate(self, x) -> None:
        self._replace(1, x)

    @property
    def accel(self) -> np.ndarray:
        """Its derivative (rad/s^2), (dim,)."""
        return self._array(2)

    @accel.setter
    def accel(self, x) -> None:
        self._replace(2, x)

    @property
    def var(self) -> np.ndarray | None:
        """The smoothed measurement noise of q* per component (rad^2), None before a fit
        with a spare degree of freedom."""
        return None if self._var is None else np.array(self._var)

    @var.setter
    def var(self, v) -> None:
        self._var = None if v is None else np.asarray(v, dtype=float).tolist()

    def clear(self) -> None:
        """Fit afresh from the next sample on (the noise estimate is kept)."""
        self.window = SampleWindow(self.dim)

    def update(self, x, t_s: float) -> Optional[float]:
        """Add the sample x (dim,) (an array or dim floats) at t_s and refit. Returns the squared residual of this
        sample per component (the hold law's guard watches it), None while the window has no
        spare degree of freedom."""
        hist = self.window
        hist.append(t_s, x)
        hist.drop_before(t_s - 0.5 / self.filter_hz, keep=4)
        self.t_s = float(t_s)
        n = len(hist)
        if n < 3:
            zeros = [0.0] * self.dim
            self._set(list(hist.rows[-1]), zeros, zeros)
            return None
        order = 2 if n >= 5 else 1
        value, rate, c2, var_c1, var_c2, rss, r2_last = fit_polynomial(
            hist.times, hist.rows, self.t_s, order)
        dof = n - (order + 1)
        resid2 = None
        var = self._var
        if dof > 0:
            fresh = [v / dof for v in rss]
            var = fresh if var is None else [0.9 * v + 0.1 * f for v, f in zip(var, fresh)]
            self._var = var
            resid2 = r2_last / self.dim
        if var is not None:
            # Shrink the derivatives by their significance: at rest they are pure
            # measurement noise, and extrapolating noise over the ~55 ms horizon is what
            # makes cheap servos jitter. A derivative b with standard error se is scaled by
            # b^2 / (b^2 + 4 se^2): ~1 while the hand moves, ~0 when it holds still. The
            # noise variance comes from the fit residuals, smoothed over frames (a 5-sample
            # window alone is too few). On floats: 3 components (see fit_polynomial).
            for j, v in enumerate(var):
                b = rate[j]
                b2 = b * b
                rate[j] = b * (b2 / (b2 + 4.0 * (var_c1 * v) + 1e-30))
                b = c2[j]
                b2 = b * b
                c2[j] = b * (b2 / (b2 + 4.0 * (var_c2 * v) + 1e-30))
        # (A cubic was tried: its extrapolation over the ~55 ms horizon amplifies the servo
        # ripple in q* enough to destabilise the loop; the quadratic is the measured best.)
        self._set(value, rate, [2.0 * c for c in c2])           # accel: d^2/dt^2 of c2 tau^2
        return resid2

    def predict(self, t_s: float) -> np.ndarray:
        """The fitted quadratic at ``t_s`` (the newest sample's value before any sample)."""
        if self.t_s is None:
            return self.value.copy()
        h = t_s - self.t_s
        return self.value + self.rate * h + 0.5 * self.accel * (h * h)

    def continue_from(self, other: "DisturbanceFit", offset: np.ndarray) -> None:
        """Take over ``other``'s samples and estimate, shifted by ``offset`` (a change of
        reference between two users of the estimate: the motion carries on, the origin moves)."""
        off = np.asarray(offset, float)
        self.window = SampleWindow(self.dim)
        for t, q in zip(other.window.t, other.window.q):
            self.window.append(float(t), q + off)
        self.value = other.value + off
        self.rate = other.rate.copy()
        self.accel = other.accel.copy()
        self.var = None if other.var is None else other.var.copy()
        self.t_s = other.t_s


def fit_polynomial(t_s: Sequence[float], rows: Sequence[Sequence[float]], t0_s: float,
                   order: int) -> tuple[list, list, list, float, float, list, float]:
    """Least-squares polynomial of order 1 or 2 in tau = t - t0_s through the samples, per
    component, on Python floats (the fit of :meth:`DisturbanceFit.update`).

    t_s: the sample times (n,) (s), n >= order + 1 and not all equal; rows: the samples, n
    sequences of dim floats; t0_s: where the polynomial is expanded (the newest time).
    Returns (c0, c1, c2, var_c1, var_c2, rss, r2_last): the coefficients of 1, tau, tau^2 per
    component (lists of dim floats; c2 zeros for order 1), the diagonal entries [1, 1] and
    [2, 2] of (A^T A)^-1 (the variances of c1 and c2 per unit noise; var_c2 0 for order 1),
    the residual sum of squares per component and the newest sample's (last row's) squared
    residual summed over the components.

    Why by hand, and how: at 5 samples x 3 components numpy's per-call cost (1-3 us) was
    most of the fit (~25 calls a frame). And instead of the normal equations in the
    monomials 1, tau, tau^2 (tau in [-0.1, 0] s: nearly collinear, their 3x3 normal matrix
    cost up to 7 of the 16 digits of c2), the fit is made in the polynomials orthogonal
    over the window's own times: 1, u = tau - mean(tau), p2 = u^2 - g u - a with g = sum u^3
    / sum u^2, a = sum u^2 / n. Each coefficient is then one projection, d = sum p (q - mean
    q) / sum p^2, and the monomial coefficients at tau = 0 (u0 = -mean tau) follow: c2 = d2,
    c1 = d1 + d2 (2 u0 - g), c0 = mean q + d1 u0 + d2 p2(u0); the projections are
    uncorrelated, so var_c1 = 1 / sum u^2 + (2 u0 - g)^2 / sum p2^2 and var_c2 = 1 / sum
    p2^2. tests/control/test_disturbance.py holds this to an exact rational least-squares
    fit and to the former numpy normal equations.
    """
    n = len(t_s)
    dim = len(rows[0])
    tau = [t - t0_s for t in t_s]
    m = sum(tau) / n            # (sum(): the same left-to-right double sum as a loop, in C)
    us = [v - m for v in tau]
    suu = 0.0
    suuu = 0.0
    for u in us:
        u2 = u * u
        suu += u2
        suuu += u2 * u
    u0 = -m
    var_c1 = 1.0 / suu
    var_c2 = 0.0
    if order == 2:
        g = suuu / suu
        a = suu / n
        p2 = [u * u - g * u - a for u in us]
        spp = 0.0
        for p in p2:
            spp += p * p
        k1 = 2.0 * u0 - g                                    # d p2 / du at u0
        p2_0 = u0 * u0 - g * u0 - a
        var_c1 += k1 * k1 / spp
        var_c2 = 1.0 / spp
    c0, c1, c2, rss = [0.0] * dim, [0.0] * dim, [0.0] * dim, [0.0] * dim
    r2_last = 0.0
    for j, col in enumerate(zip(*rows)):
        qm = sum(col) / n
        dq = [q - qm for q in col]                           # centred: no cancellation
        r2 = 0.0
        if order == 2:
            su = sp = 0.0
            for u, p, d in zip(us, p2, dq):
                su += u * d
                sp += p * d
            d1 = su / suu
            d2 = sp / spp
            for u, p, d in zip(us, p2, dq):
                r = d - d1 * u - d2 * p
                r2 += r * r
            c0[j] = qm + d1 * u0 + d2 * p2_0
            c1[j] = d1 + d2 * k1
            c2[j] = d2
        else:
            su = 0.0
            for u, d in zip(us, dq):
                su += u * d
            d1 = su / suu
            for u, d in zip(us, dq):
                r = d - d1 * u
                r2 += r * r
            c0[j] = qm + d1 * u0
            c1[j] = d1
        rss[j] = r2
        r2_last += r * r                                     # r: the last row's residual
    return c0, c1, c2, var_c1, var_c2, rss, r2_last


def predict_setpoint(q_prev: Sequence[float], rate_prev: Sequence[float],
                     value: Sequence[float], rate: Sequence[float], accel: Sequence[float],
                     horizon_s, dt_s: float, beta: float, vmax: Sequence[float],
                     ticks: Sequence[float], accel_factor: float, rate_factor: float,
                     plan_offset: Optional[Sequence[float]] = None,
                     plan_rate: Optional[Sequence[float]] = None,
                     max_step: Optional[float] = None) -> tuple[list, list]:
    """The setpoint and its extrapolation rate per joint (lists of floats).

    Feed-forward: the previous setpoint carried on at its rate; feedback: the gap to the
    predicted q* (value + rate h + accel h^2 / 2 at h = horizon_s: one horizon (s), or one per
    joint, a sequence of 3: each servo's own response and delay), closed by the factor
    ``beta`` per frame. q* already holds the measured error, so a bias in the servo estimate
    cancels. A mode adds its plan: ``plan_offset`` (where the plan goes over the horizon,
    rad) and ``plan_rate`` (its joint rate then, rad/s); ``max_step`` (rad) bounds the
    correction per frame (a mode's pull-in). Per joint in Python floats: on 3-vectors each
    numpy call (1-3 us) costs more than its arithmetic, and as array code this tail was ~25
    of them a frame.
    """
    hs = (horizon_s, horizon_s, horizon_s) if isinstance(horizon_s, (int, float)) else horizon_s
    targets, rates = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    for j in range(3):
        h = hs[j]
        acc = accel_factor * accel[j]
        q_star_pred = value[j] + rate[j] * h + 0.5 * acc * (h * h)
        v = vmax[j]
        if plan_offset is None:
            r = rate_factor * min(max(rate[j] + acc * h, -v), v)
        else:
            q_star_pred += plan_offset[j]
            r = rate_factor * min(max(rate[j] + acc * h + plan_rate[j], -v), v)
        q_ff = q_prev[j] + (rate_prev[j] + 0.5 * acc * dt_s) * dt_s
        step = beta * (q_star_pred - q_ff)
        if max_step is not None:
            step = min(max(step, -max_step), max_step)
        target = q_ff + step
        # Hysteresis of 3/4 of a firmware tick (0.5 us) while the joint is (nearly) at
        # rest: measurement noise must not dither the setpoint across a tick boundary,
        # the servo would follow every flip (the proportional law's small corrections
        # never reach a tick, which is why it is quiet at rest).
        tick = ticks[j]
        if abs(r) * dt_s < tick and abs(target - q_prev[j]) < 0.75 * tick:
            target = q_prev[j]
        targets[j], rates[j] = target, r
    return targets, rates


@dataclass(frozen=True)
class LoopTiming:
    """What a mode needs of the loop's timing for one frame (the hold law's view of it).

    t_exp_s: the frame's exposure time (capture stamp minus the camera latency estimate);
    q_exp_rad: the servo estimate at t_exp_s (3,); horizon_s: from t_exp_s to when the
    setpoint takes effect (pipeline latency, actuation delay, servo lag); accel_factor,
    rate_factor: the hold law's prediction level (1, 1 at the full level).
    """

    t_exp_s: float
    q_exp_rad: np.ndarray
    horizon_s: float
    accel_factor: float = 1.0
    rate_factor: float = 1.0


class PlanFollower:
    """The hold law's disturbance cancellation for a mode that moves the view on purpose.

    Per frame the mode gives, all in joint space through its own J^+ (at the exposure time):
    ``dq_err`` = J^+ (s - s*_plan(t_exp)), the plan's step since the previous frame
    ``dq_plan_prev`` = J^+ (s*_plan(t_exp) - s*_plan(t_prev)), where the plan goes over the
    horizon ``dq_plan_ahead`` = J^+ (s*_plan(t_exp + h) - s*_plan(t_exp)) and its joint rate
    then ``rate_plan_ahead``. The follower keeps d = q*_mode - p (the disturbance alone) in a
    :class:`DisturbanceFit` and returns the setpoint by :func:`predict_setpoint`.

    :meth:`rebase` when the plan or the reference changes under the features (a re-plan, a
    relock): the next sample moves p so that d carries on, rather than seeing a jump.
    """

    def __init__(self, cfg: Config, vmax_rad_s: Sequence[float]):
        ff = cfg.control.feedforward
        # the modes' own gain (modes.correction_gain): a plan needs the faster close, the
        # hold law's lower gain is for plants it does not know (docs/control.md, Robustness)
        self.correction_gain = float(cfg.modes.correction_gain)
        self.fit = DisturbanceFit(ff.filter_hz)
        self.vmax = [float(v) for v in vmax_rad_s]
        # one firmware tick (0.5 us of pulse, PROTOCOL.md section 3) as a joint angle, rad
        self.ticks = np.radians([0.5 / s.us_per_deg for s in cfg.servos]).tolist()
        self.reset(np.radians(cfg.kinematics.home_deg))

    def reset(self, q_rad: np.ndarray) -> None:
        """No disturbance known: d starts at q_rad, at rest."""
        self.fit.reset(np.asarray(q_rad, float))
        self.p = np.zeros(3)            # the plan's own motion in joint space (rad)
        self._rebase = True
        self.q_star = np.array(q_rad, float)
        self.dq_err = np.zeros(3)           # J^+ (s - s*_plan) of the last step (rad)

    def continue_from(self, fit: DisturbanceFit, offset=None) -> None:
        """Carry on another estimate (the hold law's, when a mode starts while holding)."""
        self.fit.continue_from(fit, np.zeros(3) if offset is None else offset)
        self.p = np.zeros(3)
        self._rebase = True

    def rebase(self) -> None:
        self._rebase = True

    @property
    def disturbance_rate(self) -> np.ndarray:
        return self.fit.rate

    def handover_offset(self, q_exp_rad: np.ndarray) -> np.ndarray:
        """The shift that puts the estimate in the hold law's terms after a relock at the last
        frame: there the hold law's q* is the joints at exposure (zero error)."""
        return np.asarray(q_exp_rad, float) - self.fit.value

    def step(self, timing: LoopTiming, dq_err: np.ndarray, q_prev: np.ndarray,
             rate_prev: np.ndarray, dt_s: float, dq_plan_prev=None, dq_plan_ahead=None,
             rate_plan_ahead=None, max_rate_rad_s: Optional[float] = None) -> tuple[list, list]:
        """One frame: the setpoint and its rate (lists of 3 floats)."""
        q_star = np.asarray(timing.q_exp_rad, float) - dq_err
        self.q_star = q_star
        self.dq_err = np.asarray(dq_err, float)
        t = timing.t_exp_s
        if dq_plan_prev is not None:
            self.p = self.p + dq_plan_prev
        if self._rebase:
            # keep d continuous: the plan's offset absorbs the jump of q* (what the estimate
            # predicted for now is the disturbance's value now)
            self._rebase = False
            fresh = self.fit.t_s is not None and len(self.fit.window) and \
                t - self.fit.t_s <= 0.5 / self.fit.filter_hz
            if fresh:
                self.p = q_star - self.fit.predict(t)
            else:
                self.p = np.zeros(3)
                self.fit.reset(q_star)
        elif self.fit.t_s is not None and t - self.fit.t_s > 0.5 / self.fit.filter_hz:
            # a gap longer than the fit's window (the mode did not step): start afresh, the
            # old samples no longer describe the motion
            self.fit.reset(q_star - self.p)
        d = q_star - self.p
        if self.fit.t_s is None or t > self.fit.t_s:      # (the same exposure again: keep)
            self.fit.update(d, t)
        beta = 1.0 - math.exp(-self.correction_gain * dt_s)
        # the fit's value is d at t; the plan's offset p brings it back to q*_mode
        value = (self.fit.value + self.p).tolist()
        ahead = [0.0, 0.0, 0.0] if dq_plan_ahead is None else list(map(float, dq_plan_ahead))
        rate_ahead = [0.0, 0.0, 0.0] if rate_plan_ahead is None else \
            list(map(float, rate_plan_ahead))
        return predict_setpoint(
            np.asarray(q_prev, float).tolist(), np.asarray(rate_prev, float).tolist(),
            value, self.fit.rate.tolist(), self.fit.accel.tolist(), timing.horizon_s, dt_s,
            beta, self.vmax, self.ticks, timing.accel_factor, timing.rate_factor,
            plan_offset=ahead, plan_rate=rate_ahead,
            max_step=None if max_rate_rad_s is None else max_rate_rad_s * dt_s)
