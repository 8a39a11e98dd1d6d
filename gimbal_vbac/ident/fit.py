"""The fits of one joint's excitation record (pure; docs/identify.md, "What is fitted").

The model of a servo seen through the camera has the structure of the controller's servo
estimate and of the simulator's plant: each servo period's pulse is the latest setpoint the
firmware received 1 ms before the period starts, held for the period (the period grid comes
from the firmware clock sync); a deadband ignores a pulse less than J ticks from the pulse the
servo settles to; the horn follows that pulse with a first-order lag tau or a second-order
response (natural frequency wn, damping zeta), rate-limited; the joint (the camera) follows
the horn within a play (backlash) -- so an underdamped horn's overshoot stays in the joint when
it is smaller than the play; and the frame stamped t_c shows the joint as it was at t_c - D.
D, the *delay*, is the camera's latency plus the servo's dead time: images cannot tell them
apart, and the law needs only their sum (it uses it as the camera latency). The angle seen is
g times the angle commanded through the config's calibration (g = +1 when it is right,
negative for a wrong ``direction``, 1/scale for a wrong ``us_per_deg``).

The model runs on a 1 ms grid, vectorised over candidate parameter sets (:class:`_Model`);
the frames are compared with it at t_c - D for every candidate delay, and the offset and the
gain, in which the model is linear, are solved for each candidate (variable projection).

1. **stairs** (the staircase of the plan, reversals included): D, the response and the play
   by a grid search refined four times; both families, the second order chosen when the
   Bayesian information criterion prefers it (its extra parameter must pay for itself).
   Frames off by more than 5 robust standard deviations (frames delivered late) are dropped
   and the fit repeated. Standard errors from the Jacobian at the optimum.
2. **deadband**: the 1-tick staircase with J = 1..25 ticks per jump: the best J brackets the
   deadband in [(J - 1)/2, J/2) us.
3. **rate limit**: the fastest motion on the big steps against what the model without a rate
   limit does there: slower by more than 15 % is a rate limit, else only a lower bound.
4. **chirp**: the whole model on the chirp's setpoints: its residual validates the fit.

Units: times s, angles rad (the commanded angle in the config's scale: ticks x tick_rad).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

__all__ = ["JointRecord", "JointFit", "ResponseFit", "fit_joint", "FitError", "held_ticks",
           "model_at", "whole_record_model", "LEAD_S"]

LEAD_S = 0.001                  # the firmware computes a period's pulse 1 ms before it starts
GRID_H_S = 0.001                # the model's time step (the play and the rate limit act on it)
D_MAX_S = 0.15                  # longest delay searched (camera latency + dead time)
OUTLIER_SIGMAS = 5.0
OUTLIER_FLOOR_RAD = math.radians(0.003)   # the tracker's noise is never below this
RATE_LIMITED_RATIO = 0.85       # seen / modelled peak speed below this: rate-limited
MAX_DEADBAND_TICKS = 25
SETTLE_PERIODS = 8              # a model starts this many periods before its first frame
# The coarse grids (their best local minima refined, then polished).
D_AXIS = np.arange(0.0, D_MAX_S + 1e-9, 0.003)
TAU_AXIS = np.geomspace(0.002, 0.2, 16)
WN_AXIS = 2 * math.pi * np.geomspace(3.0, 40.0, 14)
ZETA_AXIS = np.linspace(0.3, 1.3, 6)
PLAY_AXIS_DEG = (0.0, 0.1, 0.25, 0.5, 0.8, 1.2, 1.7, 2.3, 3.0)
REFINE_STARTS = 4               # coarse local minima refined (the landscape has several basins)
REFINE_ROUNDS = 3
COARSE_H_S = 0.004              # the coarse search's time step
LM_STARTS = 2                   # of which the best are polished by Levenberg-Marquardt
LM_ITERATIONS = 25


class FitError(ValueError):
    """The record cannot be fitted (too few frames where they were needed)."""


@dataclass
class JointRecord:
    """What one joint's excitation left: the setpoints written and the frames seen."""

    joint: int
    name: str
    tick_rad: float                 # one firmware tick in the config's scale, rad
    grid: tuple[float, float]       # (host time of a period start, period), s
    t_write_s: np.ndarray           # (M,) when each setpoint was written, host s
    ticks: np.ndarray               # (M,) int: offset from the start pulse, ticks
    phase: list                     # (M,) the plan's phase names
    reversal: np.ndarray            # (M,) bool
    t_frame_s: np.ndarray           # (F,) capture stamps
    angle_rad: np.ndarray           # (F,) the joint's angle seen (along its axis)
    off_axis_rad: np.ndarray        # (F,) the rotation no joint of ours made
    transport_s: float = 0.0        # serial write -> firmware receipt
    frame_index: Optional[np.ndarray] = None   # (F,) the source's frame counter (gaps: drops)

    def __post_init__(self):
        self.t_write_s = np.asarray(self.t_write_s, float)
        self.ticks = np.asarray(self.ticks, int)
        self.reversal = np.asarray(self.reversal, bool)
        self.t_frame_s = np.asarray(self.t_frame_s, float)
        self.angle_rad = np.asarray(self.angle_rad, float)
        self.off_axis_rad = np.asarray(self.off_axis_rad, float)
        if self.frame_index is not None:
            self.frame_index = np.asarray(self.frame_index, int)

    @property
    def t_regular_s(self) -> np.ndarray:
        """The capture stamps on the camera's own frame clock: a robust line through (frame
        index, stamp) -- the stamp of a camera that exposes at a steady rate, minus the
        jitter of its delivery (up to 5 ms RMS on USB cameras, which on a servo's transient
        at ~80 deg/s is ~0.4 deg of noise) and minus the frame period a late frame adds.
        The line's offset keeps the mean latency, so the delay stays referred to the
        capture stamps the controller sees. Without frame indices: the stamps as they are."""
        k, t = self.frame_index, self.t_frame_s
        if k is None or len(k) < 10:
            return t
        kc = k - k.mean()
        keep = np.ones(len(k), bool)
        for _ in range(4):       # least squares, then without the frames far off it (late)
            A = np.column_stack([np.ones(keep.sum()), kc[keep]])
            offset, period = np.linalg.lstsq(A, t[keep], rcond=None)[0]
            r = t - offset - period * kc
            mad = 1.4826 * float(np.median(np.abs(r[keep] - np.median(r[keep]))))
            keep = np.abs(r) <= max(4.0 * mad, 1e-5)
        return offset + period * kc

    def period_of(self, t_write_s) -> np.ndarray:
        """The period index (on the grid) each write takes effect in: the first period whose
        pulse is computed (1 ms before it starts) after the setpoint arrived."""
        t0, period = self.grid
        return np.ceil((np.asarray(t_write_s) + self.transport_s + LEAD_S - t0) / period
                       - 1e-9).astype(int)

    def t_period(self, n) -> np.ndarray:
        t0, period = self.grid
        return t0 + period * np.asarray(n, float)

    def phase_index(self, name: str) -> np.ndarray:
        return np.flatnonzero(np.array(self.phase) == name)

    def direction_before(self, i: int) -> int:
        """The direction (+1 up, -1 down, in ticks) of the last move before setpoint i."""
        for k in range(i - 1, 0, -1):
            if self.ticks[k] != self.ticks[k - 1]:
                return 1 if self.ticks[k] > self.ticks[k - 1] else -1
        return 1 if i > 0 and self.ticks[0] > 0 else -1


@dataclass(frozen=True)
class ResponseFit:
    """One family's fit on the stairs."""

    order: int                      # 1 or 2
    delay_s: float
    lag_s: float                    # first order: tau; second: 2 zeta / wn
    natural_hz: Optional[float]
    damping: Optional[float]
    play_rad: float                 # backlash in the config's scale (times |gain|: true)
    gain: float
    offset_rad: float
    rss: float
    n: int
    residual_rad: float             # RMS
    bic: float
    se: dict                        # standard errors: delay_s, lag_s, natural_hz, damping, gain

    @property
    def dyn(self) -> np.ndarray:
        return np.array([2 * math.pi * self.natural_hz, self.damping]) if self.order == 2 \
            else np.array([self.lag_s])

    @property
    def backlash_rad(self) -> float:
        return self.play_rad * abs(self.gain)


@dataclass
class JointFit:
    joint: int
    name: str
    chosen: ResponseFit
    first: ResponseFit
    second: ResponseFit
    deadband_ticks: Optional[int]   # J: ticks per jump (None: no jump within the staircase)
    deadband_residual_rad: float
    rate_rad_s: Optional[float]     # a rate limit seen, else None
    rate_seen_rad_s: float          # the fastest motion seen (the lower bound when not limited)
    rate_model_rad_s: float         # what the model without a rate limit reaches there
    chirp_residual_rad: float
    chirp_motion_rad: float         # standard deviation of the chirp's motion
    stairs_motion_rad: float        # the staircase step, as seen
    off_axis_max_rad: float
    outliers: int
    extra: dict = field(default_factory=dict)

    @property
    def backlash_rad(self) -> float:
        return self.chosen.backlash_rad

    @property
    def deadband_us(self) -> Optional[float]:
        """Midpoint of [(J - 1)/2, J/2) us (None: not seen)."""
        return None if self.deadband_ticks is None else (self.deadband_ticks - 0.5) / 2.0

    @property
    def chirp_relative(self) -> float:
        return self.chirp_residual_rad / self.chirp_motion_rad if self.chirp_motion_rad > 0 \
            else math.inf

    @property
    def stairs_relative(self) -> float:
        return self.chosen.residual_rad / self.stairs_motion_rad if self.stairs_motion_rad > 0 \
            else math.inf


# ------------------------------------------------------------------------------------------
# the model, for many candidates at once
# ------------------------------------------------------------------------------------------

def held_ticks(rec: JointRecord, n0: int, n1: int) -> np.ndarray:
    """The held setpoint (ticks) of periods n0..n1-1: the latest one taking effect at or
    before each (0 before the first)."""
    n_eff = rec.period_of(rec.t_write_s)
    order = np.argsort(n_eff, kind="stable")
    n_eff, ticks = n_eff[order], rec.ticks[order]
    idx = np.searchsorted(n_eff, np.arange(n0, n1), side="right") - 1
    return np.where(idx >= 0, ticks[np.maximum(idx, 0)], 0)


def _deadband(ticks: np.ndarray, J: int) -> np.ndarray:
    """The pulse each period's servo settles to: it follows a change of at least J ticks."""
    out = np.empty_like(ticks)
    s = ticks[0]
    for i, v in enumerate(ticks.tolist()):
        if abs(v - s) >= J:
            s = v
        out[i] = s
    return out


def _transition(dyn: np.ndarray, order: int, h: float) -> tuple[np.ndarray, ...]:
    """exp(A h) as (p00, p01, p10, p11), each (C,), of e' = -e / tau (order 1, dyn[:, 0]
    = tau) or e'' = -wn^2 e - 2 zeta wn e' (order 2, dyn = (wn rad/s, zeta)), e = horn -
    target. Eigenvalues in complex arithmetic: one formula for every damping (zeta = 1 is
    nudged off the double root)."""
    if order == 1:
        a = np.exp(-h / dyn[:, 0])
        z = np.zeros_like(a)
        return a, z, z, z
    wn, zeta = dyn[:, 0], dyn[:, 1]
    zeta = np.where(np.abs(zeta - 1.0) < 1e-6, 1.0 + 1e-6, zeta)
    r = wn * np.sqrt((zeta * zeta - 1.0).astype(complex))
    l1, l2 = -zeta * wn + r, -zeta * wn - r
    e1, e2 = np.exp(l1 * h), np.exp(l2 * h)
    d = l1 - l2
    return (((l1 * e2 - l2 * e1) / d).real, ((e1 - e2) / d).real,
            (l1 * l2 * (e2 - e1) / d).real, ((l1 * e1 - l2 * e2) / d).real)


class _Model:
    """The servo model over periods n0..n1-1 of a record, on a uniform grid of ~1 ms,
    for C candidates at once (numpy over the candidates, a Python loop over time: the play
    and the rate limit are sequential). It starts with the horn settled on the first period's
    pulse and the play taken up in ``start_dir`` (+1: the last move was up)."""

    def __init__(self, rec: JointRecord, n0: int, n1: int, start_dir: int,
                 grid_h_s: float = GRID_H_S):
        t0, period = rec.grid
        self.rec = rec
        self.n0, self.n1 = n0, n1
        self.steps = max(1, round(period / grid_h_s))
        self.h = period / self.steps
        self.t_start = t0 + period * n0
        self.ticks = held_ticks(rec, n0, n1)
        self.start_dir = start_dir

    def run(self, order: int, dyn: np.ndarray, play: np.ndarray, J=1,
            rate: Optional[np.ndarray] = None) -> np.ndarray:
        """Joint angles (C, T + 1) at t_start + k h, config-scale rad. ``play`` (C,) rad;
        ``J`` ticks per deadband jump (an int or (C,)); ``rate`` (C,) rad/s or None."""
        C = len(dyn)
        Js = np.broadcast_to(np.asarray(J), (C,))
        U = np.empty((C, len(self.ticks)))
        for j in np.unique(Js):
            U[Js == j] = _deadband(self.ticks, int(j)) * self.rec.tick_rad
        half = 0.5 * np.asarray(play, float)
        horn = U[:, 0].copy()
        v = np.zeros(C)
        joint = horn - self.start_dir * half
        steps, h = self.steps, self.h
        out = np.empty((C, len(self.ticks) * steps + 1))
        out[:, 0] = joint
        if rate is not None:
            return self._run_rate_limited(order, dyn, U, half, horn, v, joint, out,
                                          np.asarray(rate, float) * h)
        # The horn is linear within a period (its pulse is held): its state at the period
        # starts, one step a period, then every grid point of every period at once from the
        # transition's powers.
        P = len(self.ticks)
        phi = [_transition(dyn, order, h * k) for k in range(1, steps + 1)]
        P00, P01, P10, P11 = (np.stack([f[i] for f in phi], 1) for i in range(4))   # (C, steps)
        E = np.empty((C, P))
        V = np.empty((C, P))
        for i in range(P):
            e = horn - U[:, i]
            E[:, i], V[:, i] = e, v
            horn = U[:, i] + P00[:, -1] * e + P01[:, -1] * v
            if order == 2:
                v = P10[:, -1] * e + P11[:, -1] * v
        H = (U[:, :, None] + P00[:, None, :] * E[:, :, None]
             + P01[:, None, :] * V[:, :, None]).reshape(C, P * steps)
        # The play: joint_k = clip(joint_k-1, H_k - half, H_k + half), a composition of clips,
        # which is a clip again (clip(clip(x, a, b), c, d) = clip(x, clip(a, c, d), clip(b,
        # c, d))): the running composition by a doubling scan, then applied to the start.
        A = H - half[:, None]
        B = H + half[:, None]
        d = 1
        while d < A.shape[1]:
            a_new = np.clip(A[:, :-d], A[:, d:], B[:, d:])
            b_new = np.clip(B[:, :-d], A[:, d:], B[:, d:])
            A[:, d:], B[:, d:] = a_new, b_new
            d *= 2
        out[:, 1:] = np.clip(joint[:, None], A, B)
        return out

    def _run_rate_limited(self, order, dyn, U, half, horn, v, joint, out, lim) -> np.ndarray:
        """The same model stepped one grid point at a time, the horn's steps limited to
        ``lim`` (C,) rad per step."""
        p00, p01, p10, p11 = _transition(dyn, order, self.h)
        h = self.h
        m = 1
        for i in range(U.shape[1]):
            u = U[:, i]
            for _ in range(self.steps):
                e = horn - u
                e1 = p00 * e + p01 * v
                if order == 2:
                    v = p10 * e + p11 * v
                d = e1 - e
                over = np.abs(d) > lim
                if over.any():
                    e1 = np.where(over, e + np.sign(d) * lim, e1)
                    if order == 2:
                        v = np.where(over, np.sign(d) * lim / h, v)
                horn = u + e1
                np.minimum(np.maximum(joint, horn - half), horn + half, out=joint)
                out[:, m] = joint
                m += 1
        return out

    def at(self, traj: np.ndarray, t_s: np.ndarray, delays_s: np.ndarray) -> np.ndarray:
        """traj (C, T+1) at t - D for each delay: (C, len(delays), len(t)), interpolated."""
        x = (np.asarray(t_s)[None, :] - np.asarray(delays_s)[:, None] - self.t_start) / self.h
        x = np.clip(x, 0.0, traj.shape[1] - 1.000001)
        k = np.floor(x).astype(int)
        w = x - k
        return traj[:, k] * (1.0 - w) + traj[:, k + 1] * w


def _at_rows(model: "_Model", traj: np.ndarray, t_s: np.ndarray, delays_s: np.ndarray
             ) -> np.ndarray:
    """Row i of traj at t - delays[i]: (C, len(t))."""
    x = (np.asarray(t_s)[None, :] - np.asarray(delays_s)[:, None] - model.t_start) / model.h
    x = np.clip(x, 0.0, traj.shape[1] - 1.000001)
    k = np.floor(x).astype(int)
    w = x - k
    rows = np.arange(len(traj))[:, None]
    return traj[rows, k] * (1.0 - w) + traj[rows, k + 1] * w


def model_at(rec: JointRecord, fit: ResponseFit, t_s: np.ndarray, n0: int, n1: int,
             start_dir: int, J: int = 1, rate_rad_s: Optional[float] = None) -> np.ndarray:
    """The fitted model's angle (true rad, offset included) at the frames ``t_s``."""
    m = _Model(rec, n0, n1, start_dir)
    rate = None if rate_rad_s is None else np.array([rate_rad_s / max(abs(fit.gain), 1e-9)])
    traj = m.run(fit.order, fit.dyn[None], np.array([fit.play_rad]), J, rate)
    return fit.offset_rad + fit.gain * m.at(traj, t_s, np.array([fit.delay_s]))[0, 0]


def _projection_rss(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """RSS of y = c + g x, solved per row of x (..., F)."""
    yc = y - y.mean()
    xc = x - x.mean(-1, keepdims=True)
    sxy = xc @ yc
    sxx = np.einsum("...f,...f->...", xc, xc)
    return np.maximum(float(yc @ yc) - sxy * sxy / np.maximum(sxx, 1e-30), 0.0)


def _solve(x: np.ndarray, y: np.ndarray) -> tuple[float, float, np.ndarray]:
    """(offset, gain, residuals) of y = c + g x."""
    xc, yc = x - x.mean(), y - y.mean()
    g = float(xc @ yc) / max(float(xc @ xc), 1e-30)
    c = float(y.mean() - g * x.mean())
    return c, g, y - c - g * x


# ------------------------------------------------------------------------------------------
# 1. the stairs
# ------------------------------------------------------------------------------------------

def _candidates(order: int, axes: list) -> np.ndarray:
    """(C, k + 1): the product of the dynamics axes and the play axis (last column)."""
    grids = np.meshgrid(*axes, indexing="ij")
    return np.column_stack([g.ravel() for g in grids])


def _search(model: _Model, order: int, cand: np.ndarray, d_axis: np.ndarray, t: np.ndarray,
            y: np.ndarray, keep: int = 1, shape: Optional[tuple] = None
            ) -> list[tuple[np.ndarray, float, float]]:
    """The ``keep`` best (candidate row, delay, rss) of a candidate set (each with its best
    delay), best first. With the grid's ``shape``, the ones kept are local minima of the
    grid (no better neighbour), so that they start in different basins."""
    traj = model.run(order, cand[:, :-1], cand[:, -1])
    rss = np.concatenate([_projection_rss(model.at(traj, t, d_axis[k:k + 8]), y)
                          for k in range(0, len(d_axis), 8)], axis=1)       # (C, Dn)
    j = np.argmin(rss, axis=1)
    best = rss[np.arange(len(cand)), j]
    if shape is not None and keep > 1:
        grid = best.reshape(shape)
        pad = np.pad(grid, 1, constant_values=np.inf)
        neighbours = np.full(grid.shape, np.inf)
        for off in np.ndindex(*(3,) * grid.ndim):
            if all(o == 1 for o in off):
                continue
            sl = tuple(slice(o, o + n) for o, n in zip(off, grid.shape))
            neighbours = np.minimum(neighbours, pad[sl])
        minima = np.flatnonzero((grid <= neighbours).ravel())
        order_ = minima[np.argsort(best[minima])][:keep]
    else:
        order_ = np.argsort(best)[:keep]
    return [(cand[i].copy(), float(d_axis[j[i]]), float(best[i])) for i in order_]


def _refine(model: _Model, order: int, t: np.ndarray, y: np.ndarray, start, steps: list,
            d_step: float) -> tuple[np.ndarray, float, float]:
    """REFINE_ROUNDS rounds of a 5-point grid on every parameter around ``start``, halving
    the steps."""
    best, d, rss = start
    steps = list(steps)
    k = np.arange(-2, 3)
    for _ in range(REFINE_ROUNDS):
        if order == 1:
            ax = [best[0] * np.exp(steps[0] * k)]
        else:
            ax = [best[0] * np.exp(steps[0] * k), np.clip(best[1] + steps[1] * k, 0.05, 3.0)]
        ax.append(np.unique(np.maximum(best[-1] + steps[-1] * k, 0.0)))
        d_axis = np.unique(np.clip(d + d_step * k, 0.0, D_MAX_S))
        cand = _candidates(order, ax)
        (b, dd, r), = _search(model, order, cand, d_axis, t, y)
        if r <= rss:
            best, d, rss = b, dd, r
        steps = [s / 2 for s in steps]
        d_step /= 2
    return best, d, rss


def _residual_rows(model: _Model, order: int, P: np.ndarray, t: np.ndarray, y: np.ndarray
                   ) -> np.ndarray:
    """Residuals (C, F) of y = c + g x for each parameter row (dynamics..., play, delay),
    offset and gain solved per row."""
    traj = model.run(order, P[:, :-2], P[:, -2])
    x = _at_rows(model, traj, t, P[:, -1])
    xc = x - x.mean(1, keepdims=True)
    yc = y - y.mean()
    g = (xc @ yc) / np.maximum(np.einsum("cf,cf->c", xc, xc), 1e-30)
    return yc[None] - g[:, None] * xc


def _clip_params(order: int, P: np.ndarray) -> np.ndarray:
    P = P.copy()
    if order == 1:
        P[:, 0] = np.clip(P[:, 0], 1e-4, 1.0)
    else:
        P[:, 0] = np.clip(P[:, 0], 2 * math.pi * 0.5, 2 * math.pi * 200)
        P[:, 1] = np.clip(P[:, 1], 0.05, 3.0)
    P[:, -2] = np.clip(P[:, -2], 0.0, math.radians(10.0))
    P[:, -1] = np.clip(P[:, -1], 0.0, D_MAX_S)
    return P


def _levenberg_marquardt(model: _Model, order: int, t: np.ndarray, y: np.ndarray,
                         p0: np.ndarray, iterations: int = LM_ITERATIONS
                         ) -> tuple[np.ndarray, float]:
    """Polish (dynamics..., play, delay) by Levenberg-Marquardt with a forward-difference
    Jacobian (all columns in one batch of the model, four damping factors tried at once).
    Written here rather than taken from scipy: the model is this module's batch simulator,
    and the runtime dependencies stay numpy and OpenCV (the board installs no scipy)."""
    p = np.array(p0, float)
    r = _residual_rows(model, order, p[None], t, y)[0]
    rss = float(r @ r)
    lam = 1e-3
    k = len(p)
    for _ in range(iterations):
        delta = np.array([1e-3 * abs(v) if i < k - 2 else (2e-5 if i == k - 2 else 1e-4)
                          for i, v in enumerate(p)])
        P = _clip_params(order, p[None] + np.diag(delta))
        at_bound = (P - p[None]).sum(1) == 0                 # a backward step there
        P[at_bound] = _clip_params(order, p[None] - np.diag(delta))[at_bound]
        R = _residual_rows(model, order, P, t, y)
        Jm = (R - r[None]) / (P - p[None]).sum(1)[:, None]           # (k, F): dr/dp_i
        A = Jm @ Jm.T
        b = Jm @ r
        lams = lam * np.array([0.1, 1.0, 10.0, 100.0])
        trials = []
        for lm in lams:
            try:
                trials.append(p - np.linalg.solve(A + lm * np.diag(np.diag(A) + 1e-30), b))
            except np.linalg.LinAlgError:
                trials.append(p)
        T = np.array(trials)
        T[~np.isfinite(T).all(1)] = p                     # a singular step: stay
        T = _clip_params(order, T)
        RT = _residual_rows(model, order, T, t, y)
        rt = np.einsum("cf,cf->c", RT, RT)
        i = int(np.argmin(rt))
        if rt[i] < rss * (1 - 1e-9):
            improvement = (rss - rt[i]) / rss
            p, r, rss, lam = T[i], RT[i], float(rt[i]), max(lams[i] / 3.0, 1e-9)
            if improvement < 1e-6:
                break
        else:
            lam *= 100.0
            if lam > 1e6:
                break
    return p, rss


def _fit_family(model: _Model, coarse: _Model, order: int, t: np.ndarray, y: np.ndarray
                ) -> tuple[ResponseFit, np.ndarray]:
    """The coarse grid (on the coarse time grid), then its best local minima refined and
    the best two polished (on the fine one); the best of them."""
    play_axis = np.radians(PLAY_AXIS_DEG)
    if order == 1:
        axes = [TAU_AXIS, play_axis]
        steps = [0.16, math.radians(0.15)]
    else:
        axes = [WN_AXIS, ZETA_AXIS, play_axis]
        steps = [0.12, 0.12, math.radians(0.15)]
    starts = _search(coarse, order, _candidates(order, axes), D_AXIS, t, y, keep=REFINE_STARTS,
                     shape=tuple(len(a) for a in axes))
    refined = sorted((_refine(model, order, t, y, st, steps, 0.003) for st in starts),
                     key=lambda r: r[2])
    polished = [_levenberg_marquardt(model, order, t, y, np.append(b, d))
                for b, d, _ in refined[:LM_STARTS]]
    p, rss = min(polished, key=lambda r: r[1])
    dyn, play, d = p[:-2], float(p[-2]), float(p[-1])
    traj = model.run(order, dyn[None], np.array([play]))
    x = model.at(traj, t, np.array([d]))[0, 0]
    c, g, resid = _solve(x, y)
    n = len(y)
    k_par = 2 + 1 + 1 + len(dyn)                 # offset, gain, delay, play, dynamics
    bic = n * math.log(max(rss, 1e-30) / n) + k_par * math.log(n)
    se = _standard_errors(model, order, dyn, play, d, g, rss, t, y)
    if order == 1:
        fit = ResponseFit(1, d, float(dyn[0]), None, None, play, g, c, rss, n,
                          math.sqrt(rss / n), bic, se)
    else:
        wn, ze = float(dyn[0]), float(dyn[1])
        fit = ResponseFit(2, d, 2 * ze / wn, wn / (2 * math.pi), ze, play, g, c, rss, n,
                          math.sqrt(rss / n), bic, se)
    return fit, resid


def _standard_errors(model, order, dyn, play, d, g, rss, t, y) -> dict:
    """From the Jacobian of the model at the optimum (parameters: delay, dynamics, play,
    then the linear offset and gain)."""
    def x_of(dd, dy, pl):
        traj = model.run(order, np.array([dy]), np.array([pl]))
        return model.at(traj, t, np.array([dd]))[0, 0]
    x0 = x_of(d, dyn, play)
    cols = [g * (x_of(d + 2e-4, dyn, play) - x0) / 2e-4]
    names = ["delay_s"]
    for k in range(len(dyn)):
        step = 1e-3 * abs(dyn[k])
        dy = np.array(dyn, float)
        dy[k] += step
        cols.append(g * (x_of(d, dy, play) - x0) / step)
        names.append("tau" if order == 1 else ("wn", "damping")[k])
    cols += [g * (x_of(d, dyn, play + 1e-4) - x0) / 1e-4, x0, np.ones_like(x0)]
    names += ["play", "gain", "offset"]
    Jm = np.column_stack(cols)
    sigma2 = rss / max(len(y) - Jm.shape[1], 1)
    try:
        cov = np.linalg.pinv(Jm.T @ Jm) * sigma2
    except np.linalg.LinAlgError:
        return {"delay_s": math.inf, "lag_s": math.inf, "gain": math.inf}
    var = dict(zip(names, np.diag(cov)))
    se = {"delay_s": math.sqrt(max(var["delay_s"], 0.0)),
          "gain": math.sqrt(max(var["gain"], 0.0))}
    if order == 1:
        se["lag_s"] = math.sqrt(max(var["tau"], 0.0))
    else:
        wn, ze = dyn
        se["natural_hz"] = math.sqrt(max(var["wn"], 0.0)) / (2 * math.pi)
        se["damping"] = math.sqrt(max(var["damping"], 0.0))
        gv = np.zeros(len(names))
        gv[1], gv[2] = -2 * ze / wn ** 2, 2 / wn            # d(2 zeta / wn)
        se["lag_s"] = math.sqrt(max(float(gv @ cov @ gv), 0.0))
    return se


def _window(rec: JointRecord, first: int, last_exclusive: Optional[int], model_from: int
            ) -> tuple[np.ndarray, int, int, int]:
    """Frames from where setpoint ``first`` takes effect to where ``last_exclusive`` does (the
    end of the record when None), and the model's period span and start direction: the
    model starts SETTLE_PERIODS before setpoint ``model_from`` -- early enough that the moves
    before the frames (at least as large as any play) leave the play and the deadband in the
    state they are really in, whatever the state the model starts from."""
    n_eff = rec.period_of(rec.t_write_s)
    t_lo = rec.t_period(n_eff[first])
    t_hi = rec.t_period(n_eff[last_exclusive]) if last_exclusive is not None else math.inf
    tf = rec.t_regular_s
    idx = np.flatnonzero((tf >= t_lo) & (tf < t_hi))
    n0 = int(n_eff[model_from]) - SETTLE_PERIODS
    n1 = int(math.ceil((min(t_hi, tf.max()) - rec.grid[0]) / rec.grid[1])) + 2
    return idx, n0, n1, rec.direction_before(model_from)


def fit_joint(rec: JointRecord) -> JointFit:
    """All the fits of one joint's record; FitError when the record is too thin."""
    stairs, big = rec.phase_index("stairs"), rec.phase_index("big")
    if len(stairs) < 4 or len(big) == 0:
        raise FitError("the record has no staircase")
    # (the pre phase's two steps down, 3 deg at the default amplitude, set the play)
    idx, n0, n1, start_dir = _window(rec, stairs[0], big[0], 0)
    if len(idx) < 60:
        raise FitError(f"only {len(idx)} frames on the staircase, expected ~250")
    model = _Model(rec, n0, n1, start_dir)
    coarse = _Model(rec, n0, n1, start_dir, COARSE_H_S)
    t, y = rec.t_regular_s[idx], rec.angle_rad[idx]
    outliers = 0
    for _ in range(3):
        fits = [_fit_family(model, coarse, order, t, y) for order in (1, 2)]
        resid = fits[1][1] if fits[1][0].bic < fits[0][0].bic else fits[0][1]
        mad = 1.4826 * float(np.median(np.abs(resid - np.median(resid))))
        bad = np.abs(resid) > OUTLIER_SIGMAS * max(mad, OUTLIER_FLOOR_RAD)
        if not bad.any():
            break
        outliers += int(bad.sum())
        t, y = t[~bad], y[~bad]
    first, second = fits[0][0], fits[1][0]
    chosen = second if second.bic < first.bic else first
    J, db_resid = _fit_deadband(rec, chosen)
    rate, seen, modelled = _fit_rate(rec, chosen)
    chirp_r, chirp_m = _validate_chirp(rec, chosen, J, rate)
    steps = np.abs(np.diff(rec.ticks[stairs]))
    step_rad = abs(chosen.gain) * rec.tick_rad * float(np.median(steps))
    return JointFit(rec.joint, rec.name, chosen, first, second, J, db_resid, rate, seen,
                    modelled, chirp_r, chirp_m, step_rad,
                    float(np.max(rec.off_axis_rad)) if len(rec.off_axis_rad) else 0.0, outliers)


# ------------------------------------------------------------------------------------------
# 2-4. deadband, rate limit, chirp
# ------------------------------------------------------------------------------------------

def _fit_deadband(rec: JointRecord, fit: ResponseFit) -> tuple[Optional[int], float]:
    db = rec.phase_index("deadband")
    if len(db) < 3:
        return None, math.nan
    chirp, big = rec.phase_index("chirp"), rec.phase_index("big")
    # (the big steps, 2A, set the play and the deadband's settling pulse)
    idx, n0, n1, start_dir = _window(rec, db[1], chirp[0] if len(chirp) else None, big[0])
    if len(idx) < 10:
        return None, math.nan
    t, y = rec.t_regular_s[idx], rec.angle_rad[idx]
    model = _Model(rec, n0, n1, start_dir)
    Js = np.arange(1, MAX_DEADBAND_TICKS + 1)
    C = len(Js)
    traj = model.run(fit.order, np.repeat(fit.dyn[None], C, 0), np.full(C, fit.play_rad), Js)
    x = fit.gain * model.at(traj, t, np.array([fit.delay_s]))[:, 0]        # (C, F)
    r = y[None] - x
    r = r - r.mean(1, keepdims=True)
    rss = np.einsum("cf,cf->c", r, r)
    k = int(np.argmin(rss))
    J = int(Js[k])
    return (None if J >= MAX_DEADBAND_TICKS else J), math.sqrt(float(rss[k]) / len(y))


def _fit_rate(rec: JointRecord, fit: ResponseFit) -> tuple[Optional[float], float, float]:
    big = rec.phase_index("big")
    db = rec.phase_index("deadband")
    idx, n0, n1, start_dir = _window(rec, big[0], db[0] if len(db) else None,
                                     rec.phase_index("stairs")[-4])
    if len(idx) < 6:
        return None, 0.0, 0.0
    t, y = rec.t_regular_s[idx], rec.angle_rad[idx]
    m = model_at(rec, fit, t, n0, n1, start_dir)

    def peak(v):
        speed = np.abs(np.diff(v) / np.diff(t))
        return float(np.sort(speed)[-2]) if len(speed) > 1 else 0.0    # the second fastest:
    seen, modelled = peak(y), peak(m)                                  # one late frame aside
    limited = modelled > 0 and seen < RATE_LIMITED_RATIO * modelled
    return (seen if limited else None), seen, modelled


def _validate_chirp(rec: JointRecord, fit: ResponseFit, J: Optional[int],
                    rate: Optional[float]) -> tuple[float, float]:
    chirp, ret, db = rec.phase_index("chirp"), rec.phase_index("return"), \
        rec.phase_index("deadband")
    if len(chirp) < 20 or len(ret) == 0 or len(db) == 0:
        return math.nan, math.nan
    idx, n0, n1, start_dir = _window(rec, chirp[0], ret[0], rec.phase_index("big")[0])
    if len(idx) < 20:
        return math.nan, math.nan
    t, y = rec.t_regular_s[idx], rec.angle_rad[idx]
    m = model_at(rec, fit, t, n0, n1, start_dir, J if J is not None else MAX_DEADBAND_TICKS,
                 rate)
    r = (y - y.mean()) - (m - m.mean())
    return float(np.sqrt(np.mean(r * r))), float(np.std(y))


def whole_record_model(rec: JointRecord, fit: JointFit) -> np.ndarray:
    """The identified model (response, play, deadband, rate limit, delay, gain and the
    stairs' offset) at every frame of the record, from its first setpoint on (true rad)."""
    n_eff = rec.period_of(rec.t_write_s)
    n0 = int(n_eff[0]) - SETTLE_PERIODS
    t = rec.t_regular_s
    n1 = int(math.ceil((t.max() - rec.grid[0]) / rec.grid[1])) + 2
    J = fit.deadband_ticks if fit.deadband_ticks is not None else MAX_DEADBAND_TICKS
    return model_at(rec, fit.chosen, t, n0, n1, rec.direction_before(0), J, fit.rate_rad_s)
