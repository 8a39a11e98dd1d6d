"""Online estimate of the loop's timing -- the camera latency and the servo lag -- from the
tracking residual (pure; docs/control.md, "Robustness").

Why it works: the feed-forward law computes q* = q_hat(t_exp) - J^+ e, the joint angles that
would have cancelled the image error at the frame's exposure. With the right model of when the
frame was exposed (camera latency) and of how the servos follow their setpoints (lag), q* is
the hand's motion alone: smooth (0.2-2 Hz). With a wrong model it also carries the difference
between the modelled and the true joint motion -- our own corrections and the 20 ms servo
steps, at 5-20 Hz. So among candidate models the right one gives the smoothest q*: the
smallest residual of a local quadratic fit (the same fit the law uses, which follows the hand).

Each :meth:`LoopEstimator.update` replays the last ``window_s`` of setpoints and
observations for a grid of candidate (latency, lag) pairs at once (vectorised: the
firmware's sample-and-hold targets are the same for every candidate; each lag propagates
them by one matrix product), scores each candidate by that residual, and moves the estimate
towards the best when the best stands out (else the motion does not tell, and the estimate
stays). Per joint: the three servos of one gimbal differ (the plant box draws each on its
own), so each joint has its own delay (the camera latency plus its servo's dead time: images
cannot tell them apart) and response, chosen on that joint's residual (a joint's q* depends on
that joint's model only). The candidates are a net around each joint's estimate and a fixed
net over the whole box (a net of factors alone settled in local minima: a 60 ms plant read as
46 ms from the shipped 22 ms). Angles in rad, times in s on the controller clock.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .servo_estimate import JointResponse, exact_mean

__all__ = ["LoopEstimator", "LoopEstimate", "RESIDUAL_FIR"]


def _residual_fir(n: int = 5) -> np.ndarray:
    """Weights w with (w @ x) = the residual at the newest of n equally spaced samples of a
    least-squares quadratic through them (zero for any quadratic)."""
    tau = np.arange(n, dtype=float) - (n - 1)
    A = np.column_stack([np.ones(n), tau, tau * tau])
    H = A @ np.linalg.solve(A.T @ A, A.T)          # hat matrix
    return np.eye(n)[-1] - H[-1]


RESIDUAL_FIR = _residual_fir()


@dataclass(frozen=True)
class LoopEstimate:
    """The estimator's current view of the loop (for telemetry and the log)."""

    camera_latency_s: float
    servo_lag_s: float           # equivalent lag (2 zeta / wn when second-order)
    servo_natural_hz: Optional[float]
    score: float                 # residual RMS of the chosen model, rad
    contrast: float              # (estimate's score - best) / best of the last evaluation
    updates: int                 # evaluations that moved the estimate
    evaluations: int


class LoopEstimator:
    """Camera latency and servo lag from the tracking residual; see the module docstring.

    latency0_s, lag0_s: the config's model (the starting estimate, every joint). latency_range_s,
    lag_range_s: where the candidates may lie. window_s: history replayed per update. Per joint
    j: ``delays_s[j]`` (camera latency plus the servo's dead time), ``lags_s[j]`` (equivalent
    lag), ``orders[j]`` (second order); ``latency_s``, ``lag_s`` are the means (setting one
    sets every joint), ``second_order`` the family most joints have.
    """

    # Candidates: a fixed net over the plant box (docs/simulator.md: latency 0.5-3 frames plus
    # dead time, servo lags 10-50 ms), steps of ~15 % in latency (the score's valley is
    # narrow there: 10 % off doubles it) and ~47 % in lag, and each joint's estimate; then
    # around each joint's best, FINE_FACTORS of both.
    BOX_LATENCIES_S = tuple(np.geomspace(0.008, 0.12, 20).round(5).tolist())
    BOX_LAGS_S = tuple(np.geomspace(0.008, 0.08, 6).round(5).tolist())
    FINE_FACTORS = (0.9, 0.95, 1.0, 1.05, 1.1)
    MIN_IMPROVEMENT = 0.08       # a candidate must beat the estimate by 8 % to move it
    # commands kept beyond the window while no frames are observed (a mode driving), s: more
    # than _trim's 0.2 s, so that with frames _trim alone decides
    IDLE_HISTORY_MARGIN_S = 1.2
    SETTLE_S = 0.1               # replayed servo state settles from its assumed start
    ADOPT = 1.0                  # move this fraction of the way to the best per update
    DAMPING = 0.7                # zeta of the second-order candidates (hobby servos: 0.5-0.9)

    def __init__(self, latency0_s: float, lag0_s: float, *,
                 latency_range_s: tuple[float, float] = (0.0, 0.15),
                 lag_range_s: tuple[float, float] = (0.002, 0.1), window_s: float = 2.0,
                 extrapolation_cap_s: float = 0.060):
        self.delays_s = [float(latency0_s)] * 3
        self.lags_s = [float(lag0_s)] * 3
        self.orders = [False] * 3
        self.latency_range_s = latency_range_s
        self.lag_range_s = lag_range_s
        self.window_s = float(window_s)
        self.cap_s = float(extrapolation_cap_s)
        self._obs: deque[tuple[float, np.ndarray]] = deque()      # (t_capture, J^+ e)
        self._cmds: deque[tuple[float, np.ndarray, np.ndarray]] = deque()  # (t_act, q, rate)
        self.score = math.nan
        self.contrast = 0.0
        self.updates = 0
        self.evaluations = 0
        self.converged = False      # the last evaluation found every joint's estimate best
        # a move proposed once, per joint: (delay, lag, second order)
        self._pending: list[Optional[tuple[float, float, bool]]] = [None] * 3

    # the means and the majority family (telemetry, the guard's band, the config's setters)

    @property
    def latency_s(self) -> float:
        return exact_mean(self.delays_s)

    @latency_s.setter
    def latency_s(self, value: float) -> None:
        self.delays_s = [float(value)] * 3

    @property
    def lag_s(self) -> float:
        return exact_mean(self.lags_s)

    @lag_s.setter
    def lag_s(self, value: float) -> None:
        self.lags_s = [float(value)] * 3

    @property
    def second_order(self) -> bool:
        return sum(self.orders) >= 2

    @second_order.setter
    def second_order(self, value: bool) -> None:
        self.orders = [bool(value)] * 3

    def joint_natural_hz(self, j: int) -> Optional[float]:
        """Joint j's natural frequency (None: first order)."""
        return 2.0 * self.DAMPING / self.lags_s[j] / (2.0 * math.pi) if self.orders[j] else None

    def joints(self) -> tuple:
        """The estimate as the servo model takes it: three JointResponse, each joint's delay
        relative to the mean (``latency_s``)."""
        mean = self.latency_s
        return tuple(JointResponse(self.lags_s[j], self.joint_natural_hz(j), self.DAMPING,
                                   self.delays_s[j] - mean) for j in range(3))

    # ------------------------------------------------------------------ data

    def reset(self) -> None:
        """The history no longer describes one continuous loop (lock, fault, mode change);
        the estimate and whether it was confirmed are kept (the plant has not changed)."""
        self._obs.clear()
        self._cmds.clear()
        self._pending = [None] * 3

    # The history holds each vector as a copy (an array given) or as given (a tuple of
    # floats, immutable: the hold law's per-frame calls, which saves a numpy call each);
    # scores() stacks either kind into the same float64 arrays.

    def observe(self, t_capture_s: float, dq_ls) -> None:
        """A frame's J^+ e (rad, (3,) array or 3-tuple of floats), stamped with its capture
        time."""
        self._obs.append((float(t_capture_s), _held(dq_ls)))
        self._trim(t_capture_s)

    def commanded(self, t_act_s: float, q_rad, rate_rad_s) -> None:
        """A setpoint reached the firmware at t_act_s (it extrapolates it at rate_rad_s);
        each a (3,) array or a 3-tuple of floats."""
        self._cmds.append((float(t_act_s), _held(q_rad), _held(rate_rad_s)))
        # While a mode drives, frames are not observed (a mode's q* is not the law's) but the
        # controller still reports every write: the history must not grow.
        while len(self._cmds) > 1 and \
                self._cmds[1][0] < t_act_s - self.window_s - self.IDLE_HISTORY_MARGIN_S:
            self._cmds.popleft()

    def _trim(self, t_now: float) -> None:
        horizon = t_now - self.window_s
        while self._obs and self._obs[0][0] < horizon:
            self._obs.popleft()
        # keep one command older than the window: it sets the targets at the window's start
        while len(self._cmds) > 1 and self._cmds[1][0] < horizon - 0.2:
            self._cmds.popleft()

    def estimate(self) -> LoopEstimate:
        return LoopEstimate(self.latency_s, self.lag_s, self.natural_hz, self.score,
                            self.contrast, self.updates, self.evaluations)

    # ------------------------------------------------------------------ evaluation

    def update(self, grid: Optional[tuple[float, float]], lead_s: float = 0.001) -> bool:
        """One whole evaluation (:meth:`evaluation` run to its end): score the candidates on
        the history and move each joint's estimate; True when one moved. ``grid``: (host time
        of a firmware period start, period) from the clock sync (None: not synchronised yet --
        nothing to evaluate against); ``lead_s``: the firmware computes a period's pulse this
        long before the period starts."""
        moved = False
        for moved in self.evaluation(grid, lead_s):
            pass
        return bool(moved)

    def evaluation(self, grid: Optional[tuple[float, float]], lead_s: float = 0.001):
        """:meth:`update` in steps, for a caller that must not block for all of it (the law's
        background step, once per frame: the passes cost 1.5-5 ms each here, the whole ~12
        ms, several times that on the board's A53): a generator yielding None after each
        scoring pass and, last, whether an estimate moved. It scores a snapshot of the
        history taken when it starts."""
        if grid is None or len(self._obs) < 30 or len(self._cmds) < 10:
            yield False
            return
        data = self._snapshot()
        # the box nets and each joint's estimate (so that it is scored), then a fine pass per
        # joint
        lat = np.unique(np.clip(np.concatenate([self.BOX_LATENCIES_S, self.delays_s]),
                                *self.latency_range_s))
        lag = np.unique(np.clip(np.concatenate([self.BOX_LAGS_S, self.lags_s]),
                                *self.lag_range_s))
        scores = self.joint_scores(grid, lat, lag, lead_s, data=data)  # (J, K, 2, 3)
        if scores is None:
            yield False
            return
        self.evaluations += 1
        moved = False
        curs, bests = [], []
        for j in range(3):
            s_j = scores[..., j]
            # the current estimate is on the net (added to it above)
            cur = float(s_j[int(np.argmin(np.abs(lat - self.delays_s[j]))),
                            int(np.argmin(np.abs(lag - self.lags_s[j]))), int(self.orders[j])])
            jj, kk, f = np.unravel_index(int(np.argmin(s_j)), s_j.shape)
            best, lat_j, lag_j = float(s_j[jj, kk, f]), float(lat[jj]), float(lag[kk])
            # a finer pass around the best (the box nets' steps are 15-47 %)
            fine_lat = np.unique(np.clip(lat_j * np.array(self.FINE_FACTORS),
                                         *self.latency_range_s))
            fine_lag = np.unique(np.clip(lag_j * np.array(self.FINE_FACTORS), *self.lag_range_s))
            yield None
            fine = self.joint_scores(grid, fine_lat, fine_lag, lead_s, joint=j, data=data)
            if fine is not None:
                fine_j = fine[:, :, f]
                fj, fk = np.unravel_index(int(np.argmin(fine_j)), fine_j.shape)
                if fine_j[fj, fk] < best:
                    best, lat_j, lag_j = float(fine_j[fj, fk]), float(fine_lat[fj]), \
                        float(fine_lag[fk])
            curs.append(cur)
            bests.append(best)
            contrast = (cur - best) / best if best > 0 else 0.0
            if contrast <= self.MIN_IMPROVEMENT:
                self._pending[j] = None         # nothing explains this joint better
                continue
            proposal = (lat_j, lag_j, bool(f))
            # a move must be proposed twice running (within the fine net's steps): one window
            # of weak excitation can favour a wrong candidate by chance
            prev, self._pending[j] = self._pending[j], proposal
            if prev is None or prev[2] != proposal[2] or \
                    abs(prev[0] / proposal[0] - 1) > 0.11 or abs(prev[1] / proposal[1] - 1) > 0.11:
                continue
            self._pending[j] = None
            self.delays_s[j] += self.ADOPT * (proposal[0] - self.delays_s[j])
            self.lags_s[j] += self.ADOPT * (proposal[1] - self.lags_s[j])
            self.orders[j] = proposal[2]
            moved = True
        # converged: the three joints' estimates together explain the motion as well as the
        # best candidates (summed, as one joint's residual alone flickers around the threshold)
        self.score = exact_mean(curs)
        best = sum(bests)
        self.contrast = (sum(curs) - best) / best if best > 0 else 0.0
        self.converged = self.contrast <= self.MIN_IMPROVEMENT
        if moved:
            self.updates += 1
        yield moved

    @property
    def natural_hz(self) -> Optional[float]:
        """The second-order joints' mean natural frequency when most joints are second order
        (None: first order, ``lag_s``)."""
        if not self.second_order:
            return None
        return exact_mean([self.joint_natural_hz(j) for j in range(3) if self.orders[j]])

    def scores(self, grid: tuple[float, float], latencies_s: np.ndarray, lags_s: np.ndarray,
               lead_s: float = 0.001) -> Optional[np.ndarray]:
        """Residual RMS (rad) of q* over the three joints for every candidate, the same for
        each joint: (latency J, equivalent lag K, family 2)."""
        s = self.joint_scores(grid, latencies_s, lags_s, lead_s)
        return None if s is None else np.sqrt(np.mean(s * s, axis=3))

    def _snapshot(self) -> tuple:
        """The history as arrays: (t_capture (N,), J^+ e (N, 3), t_act (M,), q (M, 3), rate
        (M, 3))."""
        return (np.array([o[0] for o in self._obs]), np.array([o[1] for o in self._obs]),
                np.array([c[0] for c in self._cmds]), np.array([c[1] for c in self._cmds]),
                np.array([c[2] for c in self._cmds]))

    def joint_scores(self, grid: tuple[float, float], latencies_s: np.ndarray,
                     lags_s: np.ndarray, lead_s: float = 0.001, joint: Optional[int] = None,
                     data: Optional[tuple] = None) -> Optional[np.ndarray]:
        """Residual RMS (rad) of each joint's q* for every candidate: (latency J, equivalent
        lag K, family 2: first-order lag, second-order with DAMPING and the same 2 zeta / wn,
        joint 3); ``joint`` given, that joint's alone (J, K, 2). ``data``: a
        :meth:`_snapshot` of the history to score (default: the history now)."""
        t_cap, y, t_act, q_c, r_c = self._snapshot() if data is None else data
        t0, period = grid
        # the replay starts at a period start after the first setpoint (the servo state is
        # taken as settled there) and scores the frames exposed SETTLE_S later
        k0 = math.ceil((t_act[0] + lead_s - t0) / period)
        k1 = math.ceil((t_cap[-1] - t0) / period) + 1
        t_p = t0 + period * np.arange(k0, k1)                         # period starts (P,)
        keep = t_cap - float(latencies_s.max()) >= t_p[0] + self.SETTLE_S
        if keep.sum() < 30:
            return None
        t_cap, y = t_cap[keep], y[keep]
        # the pulse of each period: the latest setpoint received lead_s before it starts,
        # extrapolated to the start (capped), held for the period
        idx = np.searchsorted(t_act, t_p - lead_s + 1e-9, side="right") - 1
        if idx[0] < 0:
            return None
        dt = np.clip(t_p - t_act[idx], 0.0, self.cap_s)
        held = q_c[idx] + r_c[idx] * dt[:, None]                      # (P, 3)
        if joint is not None:
            held, y = held[:, joint:joint + 1], y[:, joint:joint + 1]  # (P, 1), (N, 1)
        dim = held.shape[1]
        # candidates: first-order lags, then second-order responses of the same lags
        wn = 2.0 * self.DAMPING / lags_s
        n_lag = len(lags_s)
        # servo state (angle, rate) at each period start: one exact step per period
        P = len(t_p)
        f00, f01, f10, f11 = _steps(lags_s, wn, self.DAMPING, np.array([period]))
        f00, f01, f10, f11 = (a[:, 0, None] for a in (f00, f01, f10, f11))   # (2K, 1)
        q = np.empty((2 * n_lag, P, dim))
        v = np.zeros((2 * n_lag, dim))
        q[:, 0] = held[0]
        for i in range(P - 1):
            e = q[:, i] - held[i]
            q[:, i + 1] = held[i] + f00 * e + f01 * v
            v = f10 * e + f11 * v
            if i == 0:
                v_hist = np.empty((2 * n_lag, P, dim))
                v_hist[:, 0] = 0.0
            v_hist[:, i + 1] = v
        # joints at each candidate exposure time, from the start of its period
        t_e = t_cap[None, :] - latencies_s[:, None]                   # (J, N)
        pidx = np.floor((t_e - t0) / period + 1e-9).astype(int) - k0
        if pidx.min() < 0 or pidx.max() >= P:
            return None
        frac = t_e - t_p[pidx]                                        # (J, N)
        g00, g01, _, _ = _steps(lags_s, wn, self.DAMPING, frac.reshape(-1))
        shape = (2 * n_lag,) + frac.shape + (1,)
        g00, g01 = g00.reshape(shape), g01.reshape(shape)             # (2K, J, N, 1)
        h = held[pidx]                                                # (J, N, 3)
        e = q[:, pidx] - h[None]                                      # (2K, J, N, 3)
        qe = h[None] + g00 * e + g01 * v_hist[:, pidx]
        q_star = qe - y[None, None]                                   # (2K, J, N, 3)
        win = np.lib.stride_tricks.sliding_window_view(q_star, len(RESIDUAL_FIR), axis=2)
        resid = win @ RESIDUAL_FIR                                    # (2K, J, N-4, 3)
        rms = np.sqrt(np.mean(resid * resid, axis=2))                 # (2K, J, dim)
        out = rms.reshape(2, n_lag, -1, dim).transpose(2, 1, 0, 3)    # (J, K, 2, dim)
        return out if joint is None else out[..., 0]


def _held(x):
    """What the history keeps of a vector: a tuple of floats as it is, else a float copy."""
    return x if type(x) is tuple else np.array(x, float)


def _steps(lags_s: np.ndarray, wn: np.ndarray, zeta: float,
           h: np.ndarray) -> tuple[np.ndarray, ...]:
    """Transition coefficients (phi00, phi01, phi10, phi11), each (2K, len(h)): rows 0..K-1 a
    first-order lag (the rate is not a state: phi01 = phi10 = phi11 = 0), rows K..2K-1 an
    underdamped second-order response (zeta < 1) of natural frequency wn."""
    h = h[None, :]
    a = np.exp(-h / lags_s[:, None])
    z = np.zeros_like(a)
    w = wn[:, None]
    s = zeta * w
    wd = w * math.sqrt(1.0 - zeta * zeta)
    ex = np.exp(-s * h)
    c, sn = np.cos(wd * h), np.sin(wd * h)
    p00 = ex * (c + s / wd * sn)
    p01 = ex * sn / wd
    p10 = -ex * w * w / wd * sn
    p11 = ex * (c - s / wd * sn)
    return (np.vstack([a, p00]), np.vstack([z, p01]), np.vstack([z, p10]), np.vstack([z, p11]))
