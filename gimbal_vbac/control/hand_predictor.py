"""Predict the disturbance q* (the hand's motion in joint space) over the loop's horizon with
linear predictors learned online (pure; no I/O).

The hold law extrapolates q* from its local quadratic fit (:class:`DisturbanceFit`): on a
hand-held base that leaves most of its error at the 55-100 ms horizons of the loop (the
hand's own motion extrapolated by the quadratic, noise-free: 0.16 deg at 55 ms, 0.54 deg at
100 ms; docs/control.md, "Predicting the hand"). A hand's motion is not a polynomial but it
is correlated over much longer than the quadratic's window: a linear predictor on the last
``taps`` samples, fitted to the motion seen, uses that. Per joint, one least-squares
predictor per horizon k = 1..``steps`` frames ahead (direct, not an iterated one-step model:
its errors do not compound), all on the same regressor -- the last ``taps`` samples relative
to the newest, so a constant offset of q* does not matter -- with exponential forgetting
(``forget`` per frame: a memory of ~1 / (1 - forget) frames, the hand's style changes).
The prediction at a fractional horizon is the quadratic through the three nearest k.

The predictor is used only where it has proven better: each joint's and horizon's
out-of-sample squared error (each predictor scored on the samples that arrived after it
predicted them, before it learned from them) is compared with the quadratic's on the same
samples (:meth:`better`). On a plant or a hand where it does not help, the law keeps the
quadratic.

Samples are assumed one frame period apart: one or two missing frames are filled in by
linear interpolation (not scored), a longer gap restarts the regressor (the learned
predictors stay: they describe the hand, not the last frames); where the frames come at
another period than the one given (a camera below its configured rate, a replay) by more
than PERIOD_TOLERANCE, it is not used (:meth:`better` says no). A joint that has not moved
keeps its former predictor (or none); non-finite samples restart the regressor.
Why by hand: the online direct multi-step least squares with forgetting is a few small
numpy products; no library we use has it.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Optional, Sequence

import numpy as np

__all__ = ["HandPredictor"]


class HandPredictor:
    """q*(t + h) and its rate, per joint, from the recent q* samples (rad, s).

    :meth:`observe` a sample per frame (with the quadratic fit's value, rate and accel at it,
    for the comparison); :meth:`learn` once per frame off the latency path; :meth:`predict`
    where the law needs q* at its horizons; :meth:`better` per joint whether to.
    """

    # An error estimate over the last ~2 s of frames decides, a tenth lower to switch.
    SCORE_TAU_FRAMES = 90
    MARGIN = 0.9
    # The measured frame period may differ from period_s by this much (the learned k-frame
    # predictors and the scores at k period_s are then still about the same horizons).
    PERIOD_TOLERANCE = 0.05
    MAX_FILLED = 2                   # missing frames filled in; more restart the regressor

    def __init__(self, period_s: float, taps: int = 12, steps: int = 6,
                 forget: float = 0.998, ridge: float = 1e-6, dim: int = 3):
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = float(period_s)
        self.taps, self.steps, self.dim = int(taps), int(steps), int(dim)
        self.forget, self.ridge = float(forget), float(ridge)
        # the learning needs the newest sample, steps targets ahead of a regressor of taps
        self._need = self.taps + self.steps + 1
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new lock: another scene, maybe another hand)."""
        p, k, d = self.taps, self.steps, self.dim
        self._G = np.zeros((d, p, p))          # sum of forget^age phi phi^T per joint
        self._B = np.zeros((d, p, k))          # ... phi y^T
        self._C: Optional[np.ndarray] = None   # (dim, taps, steps) predictor weights
        self._n_learned = 0
        self._err_ar = np.zeros((d, k))        # running mean squared errors (rad^2)
        self._err_quad = np.zeros((d, k))
        self._n_scored = 0
        self.period_measured_s = self.period_s  # running mean of the frames' period
        self.restarts = 0                      # regressor restarts (gaps, bad samples)
        self.restart()
        self.restarts = 0

    def restart(self) -> None:
        """A gap in the samples: the regressor starts again, the predictors stay."""
        self.restarts += 1
        self._x: deque = deque(maxlen=self._need)      # q* samples (tuples, rad)
        self._fit: deque = deque(maxlen=self._need)    # the quadratic's (value, rate, accel)
        self._t_last: Optional[float] = None
        self._fresh = False
        self._count = 0                  # samples observed since the restart
        self._prepared: Optional[tuple] = None    # (count, sums, weights): see _prepare

    @property
    def ready(self) -> bool:
        """Predictors learned and a full regressor at hand."""
        return self._C is not None and len(self._x) > self.taps

    def observe(self, q_star: Sequence[float], t_s: float, quad=None) -> None:
        """A q* sample at t_s (s); quad: the quadratic fit's (value, rate, accel) lists at it.
        One or two frames missing before it are filled in; a gap of another length restarts
        the regressor, as does a sample that is not finite (it is not kept)."""
        x = tuple(float(v) for v in q_star)
        if not all(math.isfinite(v) for v in x) or not math.isfinite(t_s):
            self.restart()
            return
        if self._t_last is not None:
            dt = t_s - self._t_last
            # one frame on (a camera's stamps jitter: up to 1.5 periods), or more with the
            # frames between missing; a sample not after the last one restarts
            frames = 1 if 0 < dt <= 1.5 * self.period_s else round(dt / self.period_s)
            if not (dt > 0 and 1 <= frames <= 1 + self.MAX_FILLED):
                self.restart()
            else:
                self.period_measured_s += (dt / frames - self.period_measured_s) / 45.0
                last = self._x[-1]
                for m in range(1, frames):       # missing frames: on the line between
                    u = m / frames
                    self._x.append(tuple(a + u * (b - a) for a, b in zip(last, x)))
                    self._fit.append(None)       # (not scored: no quadratic there)
                    self._count += 1
        self._t_last = t_s
        self._x.append(x)
        self._fit.append(quad)
        self._fresh = True
        self._count += 1

    def learn(self) -> None:
        """Score, then learn from, the regressor ``steps`` samples back, whose targets are all
        in now (once per new sample; off the latency path: a few small numpy products); and
        prepare the next sample's prediction."""
        if not self._fresh:
            return
        self._fresh = False
        if len(self._x) >= self._need:
            self._learn()
        self._prepare()

    def _prepare(self) -> None:
        """The next sample x_0's offsets k frames ahead are sum_j (x_-j - x_0) C_jk =
        sums_k - x_0 weights_k with sums_k = sum_j x_-j C_jk, weights_k = sum_j C_jk over
        the samples at hand now: computed here, off the latency path, the step is left 2 x
        steps floats a joint (numpy's per-call cost would be most of it)."""
        if self._C is None or len(self._x) < self.taps:
            self._prepared = None
            return
        recent = np.array([self._x[-j] for j in range(1, self.taps + 1)])   # (taps, dim)
        sums = np.einsum("pd,dpk->dk", recent, self._C).tolist()
        weights = self._C.sum(axis=1).tolist()
        self._prepared = (self._count, sums, weights)

    def _learn(self) -> None:
        x = np.array(self._x)                           # (need, dim), oldest first
        p = self.taps
        base = x[p]                                     # the regressor's newest sample
        phi = x[p - 1::-1] - base                       # (taps, dim): x_{i-j} - x_i
        y = x[p + 1:] - base                            # (steps, dim): x_{i+k} - x_i
        if self._C is not None:
            self._score(phi, y, self._fit[p])
        G, B = self._G, self._B
        G *= self.forget
        B *= self.forget
        G += np.einsum("pd,qd->dpq", phi, phi)
        B += np.einsum("pd,kd->dpk", phi, y)
        self._n_learned += 1
        if self._n_learned >= 3 * p:
            # ridge relative to the regressor's own scale (rad^2 varies with the motion); a
            # joint that has not moved (no scale: G = 0) keeps its former predictor, or none
            # (zeros: q* stays where it is)
            scale = np.einsum("dpp->d", G) / p
            moved = scale > 1e-24
            C = np.zeros((self.dim, p, self.steps)) if self._C is None else self._C.copy()
            if moved.any():
                eye = np.eye(p)
                C[moved] = np.linalg.solve(G[moved] + (self.ridge * scale[moved])[:, None, None]
                                           * eye, B[moved])
            self._C = C

    def _score(self, phi: np.ndarray, y: np.ndarray, quad) -> None:
        """Both predictors' squared errors on the targets y of the regressor phi (a sample
        filled in, without the quadratic's values, is not scored)."""
        if quad is None:
            return
        pred = np.einsum("pd,dpk->kd", phi, self._C)              # (steps, dim)
        value, rate, accel = (np.asarray(v, float) for v in quad)
        h = np.arange(1, self.steps + 1)[:, None] * self.period_s
        base = np.asarray(self._x[self.taps])
        q_pred = value + rate * h + 0.5 * accel * h * h - base       # (steps, dim)
        alpha = 1.0 / min(self._n_scored + 1, self.SCORE_TAU_FRAMES)
        self._err_ar += alpha * (((pred - y) ** 2).T - self._err_ar)
        self._err_quad += alpha * (((q_pred - y) ** 2).T - self._err_quad)
        self._n_scored += 1

    def better(self, horizons_s: Sequence[float]) -> list:
        """Per joint: has this predictor's error at the horizon (s) been lower than the
        quadratic's (by MARGIN, over the last ~SCORE_TAU_FRAMES frames)?"""
        if not self.ready or self._n_scored < self.SCORE_TAU_FRAMES // 2 or \
                abs(self.period_measured_s / self.period_s - 1.0) > self.PERIOD_TOLERANCE:
            return [False] * self.dim
        out = []
        for d in range(self.dim):
            k = horizons_s[d] / self.period_s
            if k > self.steps + 0.5:            # beyond what was learned and scored
                out.append(False)
                continue
            kk = min(max(int(round(k)), 1), self.steps) - 1
            out.append(bool(self._err_ar[d, kk] < self.MARGIN * self._err_quad[d, kk]))
        return out

    def quadratic_error(self, horizons_s: Sequence[float]) -> list:
        """Per joint, the quadratic's RMS error (rad) at the horizon, as scored."""
        out = []
        for d in range(self.dim):
            kk = min(max(int(round(horizons_s[d] / self.period_s)), 1), self.steps) - 1
            out.append(math.sqrt(float(self._err_quad[d, kk])))
        return out

    def predict(self, horizons_s: Sequence[float]) -> tuple[list, list]:
        """q* at the newest sample's time + h (rad) and its rate there (rad/s), per joint
        (h per joint, s; beyond ``steps`` frames it extrapolates the last three)."""
        x = self._x
        newest = x[-1]
        prep = self._prepared
        if prep is not None and prep[0] == self._count - 1:
            _, sums, weights = prep
            ahead = [[s - newest[d] * w for s, w in zip(sums[d], weights[d])]
                     for d in range(self.dim)]
        else:      # (not prepared for this sample: learn() did not run since the last one)
            recent = np.array([x[-1 - j] for j in range(1, self.taps + 1)])
            ahead = np.einsum("pd,dpk->dk", recent - np.asarray(newest), self._C).tolist()
        values, rates = [], []
        T = self.period_s
        for d in range(self.dim):
            ks = [0.0] + ahead[d]                        # offsets at k = 0..steps frames
            kf = max(horizons_s[d] / T, 0.0)
            k0 = min(int(kf), self.steps - 2)
            a, b, c = ks[k0], ks[k0 + 1], ks[k0 + 2]
            u = kf - k0
            curv = c - 2.0 * b + a
            values.append(newest[d] + a + u * (b - a) + 0.5 * u * (u - 1.0) * curv)
            rates.append(((b - a) + (u - 0.5) * curv) / T)
        return values, rates
