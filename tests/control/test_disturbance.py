"""The disturbance estimate shared by the hold law and the modes (control/disturbance.py), by
value: the quadratic fit, its continuation, the setpoint tail, and the mode's separation of
its own plan from the hand's motion."""

import math
from fractions import Fraction

import numpy as np
import pytest

from gimbal_vbac.config import SIM_CONFIG, load_config
from gimbal_vbac.control.disturbance import (DisturbanceFit, LoopTiming, PlanFollower,
                                             fit_polynomial, predict_setpoint)
from gimbal_vbac.control.ibvs import inv_spd_small

CFG = load_config(SIM_CONFIG)
DT = 1.0 / 45.0


def test_fit_recovers_a_quadratic_and_predicts_it():
    fit = DisturbanceFit(filter_hz=5.0)
    q = lambda t: np.array([0.1 + 0.5 * t + 0.3 * t * t, -0.2 * t, 0.05])   # rad
    for k in range(20):
        fit.update(q(k * DT), k * DT)
    t = 19 * DT
    np.testing.assert_allclose(fit.value, q(t), atol=1e-12)
    # derivatives of an exact quadratic, shrunk only by the residual noise the first (linear)
    # fits of the window saw, smoothed over frames: b^2 / (b^2 + 4 se^2) is within 1e-4 of 1
    # for the rate, ~0.96 for the acceleration (its standard error is ~10x larger)
    np.testing.assert_allclose(fit.rate, [0.5 + 0.6 * t, -0.2, 0.0], rtol=1e-4, atol=1e-9)
    np.testing.assert_allclose(fit.accel, [0.6, 0.0, 0.0], rtol=0.06, atol=1e-6)
    assert fit.accel[0] <= 0.6
    np.testing.assert_allclose(fit.predict(t + 0.05), q(t + 0.05), atol=1e-4)
    # the window: the last 1 / (2 filter_hz) = 0.1 s (5 samples at 45 Hz)
    assert len(fit.window) == 5


def test_fit_starts_at_rest_and_shrinks_noise_at_rest():
    fit = DisturbanceFit(filter_hz=5.0)
    fit.update(np.array([1.0, 2.0, 3.0]), 0.0)
    assert np.array_equal(fit.value, [1.0, 2.0, 3.0]) and not fit.rate.any()
    rng = np.random.default_rng(3)
    for k in range(1, 60):
        fit.update(rng.normal(0.0, 1e-4, 3), k * DT)      # noise at rest, 0.006 deg
    # a fit of pure noise would give rates of ~1e-4 / 0.05 s = 2e-3 rad/s
    assert np.abs(fit.rate).max() < 5e-4


def test_continue_from_shifts_the_samples_and_keeps_the_motion():
    a = DisturbanceFit(5.0)
    for k in range(10):
        a.update(np.array([0.2 * k * DT, 0.0, 0.0]), k * DT)
    b = DisturbanceFit(5.0)
    off = np.array([0.5, -0.1, 0.0])
    b.continue_from(a, off)
    np.testing.assert_allclose(b.value, a.value + off)
    np.testing.assert_allclose(b.rate, a.rate)
    np.testing.assert_allclose(b.window.q, a.window.q + off)
    # it carries on: the next sample of the same motion, shifted, fits as before
    b.update(np.array([0.2 * 10 * DT, 0.0, 0.0]) + off, 10 * DT)
    assert b.rate[0] == pytest.approx(0.2, abs=1e-9)


def test_predict_setpoint_closes_the_gap_adds_the_plan_and_bounds_the_step():
    ticks, vmax = [1e-3] * 3, [10.0] * 3
    # at rest, far from q*: moves beta of the gap (the previous setpoint carried at rate 0)
    t, r = predict_setpoint([0.0] * 3, [0.0] * 3, [0.1, 0.0, 0.0], [0.0] * 3, [0.0] * 3,
                            0.05, DT, 0.5, vmax, ticks, 1.0, 1.0)
    assert t == pytest.approx([0.05, 0.0, 0.0]) and r == [0.0, 0.0, 0.0]
    # q* moving at 1 rad/s: predicted over the horizon, the firmware's rate is q*'s rate
    t, r = predict_setpoint([0.0] * 3, [1.0, 0, 0], [0.0] * 3, [1.0, 0, 0], [0.0] * 3,
                            0.05, DT, 1.0, vmax, ticks, 1.0, 1.0)
    assert t[0] == pytest.approx(0.05) and r[0] == pytest.approx(1.0)
    # a mode's plan: its offset over the horizon and its rate add to the disturbance's
    t, r = predict_setpoint([0.0] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3, 0.05, DT,
                            1.0, vmax, ticks, 1.0, 1.0, plan_offset=[0.02, 0, 0],
                            plan_rate=[0.4, 0, 0])
    assert t[0] == pytest.approx(0.02) and r[0] == pytest.approx(0.4)
    # the pull-in bound
    t, _ = predict_setpoint([0.0] * 3, [0.0] * 3, [0.1, -0.1, 0.0], [0.0] * 3, [0.0] * 3,
                            0.05, DT, 1.0, vmax, ticks, 1.0, 1.0, plan_offset=[0.0] * 3,
                            plan_rate=[0.0] * 3, max_step=0.01)
    assert t[:2] == pytest.approx([0.01, -0.01])
    # within 3/4 of a tick at rest: the setpoint stays (no dither across a tick)
    t, _ = predict_setpoint([0.3] * 3, [0.0] * 3, [0.3 + 5e-4] * 3, [0.0] * 3, [0.0] * 3,
                            0.05, DT, 1.0, vmax, ticks, 1.0, 1.0)
    assert t == [0.3, 0.3, 0.3]


def test_follower_separates_the_plan_from_the_hand():
    """q*_mode = the plan's joint path + the hand's motion; told the plan's steps, the
    follower's fit sees the hand alone (its rate), and the setpoint goes where both go."""
    f = PlanFollower(CFG, [10.0] * 3)
    f.reset(np.zeros(3))
    plan = lambda t: np.array([0.6 * (10 * t ** 3 - 15 * t ** 4 + 6 * t ** 5), 0.0, 0.0])
    hand = lambda t: np.array([0.3 * math.sin(2.0 * t), 0.1 * t, 0.0])   # rad
    q_cmd, rate = np.zeros(3), np.zeros(3)
    h = 0.05
    for k in range(40):
        t = k * DT
        q_exp = q_cmd.copy()                      # where the servos are (any: q* cancels it)
        q_star = plan(t) + hand(t)
        timing = LoopTiming(t, q_exp, h)
        targets, rates = f.step(timing, q_exp - q_star, q_cmd, rate, DT,
                                dq_plan_prev=plan(t) - plan(t - DT) if k else np.zeros(3),
                                dq_plan_ahead=plan(t + h) - plan(t),
                                rate_plan_ahead=(plan(t + h + 1e-6) - plan(t + h)) / 1e-6)
        q_cmd, rate = np.array(targets), np.array(rates)
    t = 39 * DT
    hand_rate = np.array([0.6 * math.cos(2.0 * t), 0.1, 0.0])
    np.testing.assert_allclose(f.fit.rate, hand_rate, atol=2e-3)          # the hand alone
    # the setpoint closes 73 % of the gap to where both will be a horizon ahead (beta)
    beta = 1.0 - math.exp(-CFG.control.feedforward.correction_gain * DT)
    goal = plan(t + h) + hand(t) + hand_rate * h
    assert abs(q_cmd[0] - goal[0]) < (1 - beta) * 0.05 + 2e-3


def test_follower_rebase_keeps_the_disturbance_continuous():
    """A re-plan moves s*_plan under the features: q*_mode jumps by the change, the hand does
    not. After rebase() the fit's rate carries on through the jump."""
    f = PlanFollower(CFG, [10.0] * 3)
    f.reset(np.zeros(3))
    hand = lambda t: np.array([0.2 * t, 0.0, 0.0])
    jump = np.zeros(3)
    for k in range(30):
        t = k * DT
        if k == 15:
            jump = np.array([0.05, 0.02, 0.0])   # the new plan's reference: q* 3 deg away
            f.rebase()
        q_star = hand(t) + jump
        f.step(LoopTiming(t, np.zeros(3), 0.05), -q_star, np.zeros(3), np.zeros(3), DT)
        if k >= 15:
            assert f.fit.rate[0] == pytest.approx(0.2, abs=1e-6), k
            assert abs(f.fit.rate[1]) < 1e-6
    np.testing.assert_allclose(f.fit.value + f.p, hand(29 * DT) + jump, atol=1e-9)


# ----------------------------------------------------------------------------- the fit's maths
def _exact_poly_fit(t, rows, t0, order):
    """Exact rational least squares on the same float inputs: (c (order + 1, dim), diagonal
    of (A^T A)^-1, rss (dim,), the last row's |r|^2), A = [1, tau, tau^2], tau = t - t0 (the
    subtraction in floats, as the code does)."""
    taus = [Fraction(float(v) - float(t0)) for v in t]
    n, k = len(taus), order + 1
    A = [[tau ** p for p in range(k)] for tau in taus]
    M = [[sum(A[r][i] * A[r][j] for r in range(n)) for j in range(k)] +
         [Fraction(int(i == j)) for j in range(k)] for i in range(k)]
    for i in range(k):                                        # Gauss-Jordan: (A^T A)^-1
        M[i] = [x / M[i][i] for x in M[i]]
        for r in range(k):
            if r != i:
                M[r] = [x - M[r][i] * y for x, y in zip(M[r], M[i])]
    inv = [row[k:] for row in M]
    Q = [[Fraction(float(x)) for x in row] for row in rows]
    dim = len(Q[0])
    c = [[sum(inv[i][l] * sum(A[r][l] * Q[r][j] for r in range(n)) for l in range(k))
          for j in range(dim)] for i in range(k)]
    res = [[Q[r][j] - sum(A[r][i] * c[i][j] for i in range(k)) for j in range(dim)]
           for r in range(n)]
    rss = [sum(res[r][j] ** 2 for r in range(n)) for j in range(dim)]
    as_f = lambda a: np.array(a, dtype=float)          # noqa: E731
    return (as_f([[float(x) for x in row] for row in c]), as_f([inv[i][i] for i in range(k)]),
            as_f([float(x) for x in rss]), float(sum(x * x for x in res[-1])))


def _numpy_normal_equations(t, rows, t0, order):
    """The fit as DisturbanceFit.update computed it before fit_polynomial (43a7454): normal
    equations in the monomials, cofactor inverse."""
    n = len(t)
    A = np.empty((n, order + 1))
    A[:, 0] = 1.0
    np.subtract(t, t0, out=A[:, 1])
    if order == 2:
        np.multiply(A[:, 1], A[:, 1], out=A[:, 2])
    AtA_inv = inv_spd_small(A.T @ A)
    coef = AtA_inv @ (A.T @ np.asarray(rows))
    return coef, AtA_inv.diagonal()


def _windows(rng, count):
    """q* windows as the law sees them: 3-9 samples ~45 fps apart with jitter, late in a
    run (t ~ 100 s), a hand's motion (0.3 rad, up to ~1 rad/s, 3 rad/s^2) plus noise."""
    for _ in range(count):
        n = int(rng.integers(3, 10))
        t = 100.0 + np.cumsum(rng.uniform(0.5, 1.5, n)) * DT
        tau = t - t[-1]
        q = (rng.normal(0.0, 0.3, 3) + np.outer(tau, rng.normal(0.0, 1.0, 3))
             + np.outer(tau * tau, rng.normal(0.0, 3.0, 3)) + rng.normal(0.0, 1e-4, (n, 3)))
        yield t, q, (2 if n >= 5 else 1)


def test_fit_polynomial_equals_exact_least_squares():
    """The orthogonal-polynomial closed form against exact rational arithmetic on the same
    floats: coefficients, their unit variances, residual sums, to 1e-12 relative."""
    rng = np.random.default_rng(11)
    for t, q, order in _windows(rng, 150):
        c0, c1, c2, v1, v2, rss, r2 = fit_polynomial(t.tolist(), q.tolist(), float(t[-1]), order)
        c_ex, inv_diag, rss_ex, r2_ex = _exact_poly_fit(t, q, t[-1], order)
        got = np.array([c0, c1, c2][:order + 1])
        np.testing.assert_allclose(got, c_ex, rtol=1e-12, atol=0)
        np.testing.assert_allclose([v1, v2][:order], inv_diag[1:], rtol=1e-12, atol=0)
        if order == 1:
            assert c2 == [0.0, 0.0, 0.0] and v2 == 0.0
        np.testing.assert_allclose(rss, rss_ex, rtol=1e-9, atol=0)   # (residuals ~1e-4)
        assert r2 == pytest.approx(r2_ex, rel=1e-9)


def test_fit_polynomial_differs_from_the_former_numpy_fit_by_its_round_off_only():
    """Against the normal equations DisturbanceFit used before: equal to 1e-12 (relative to
    each coefficient's largest component) where those kept 12 digits, and otherwise no
    farther from them than they are from the exact fit (the monomials' normal matrix cost
    the acceleration up to ~7 digits)."""
    rng = np.random.default_rng(12)
    for t, q, order in _windows(rng, 150):
        c0, c1, c2, v1, v2, *_ = fit_polynomial(t.tolist(), q.tolist(), float(t[-1]), order)
        got = np.array([c0, c1, c2][:order + 1])
        old, old_diag = _numpy_normal_equations(t, q, t[-1], order)
        exact, inv_diag, *_ = _exact_poly_fit(t, q, t[-1], order)
        scale = np.abs(exact).max(axis=1, keepdims=True)
        old_err = np.abs(old - exact) / scale
        np.testing.assert_array_less(np.abs(got - old) / scale, old_err + 1e-12)
        np.testing.assert_allclose([v1, v2][:order], old_diag[1:],
                                   rtol=1e-12 + float(np.max(np.abs(old_diag - inv_diag) / inv_diag)))
    # where the former fit kept its digits (a linear fit), the two agree to 1e-12
    for t, q, _ in _windows(rng, 50):
        got = np.array(fit_polynomial(t.tolist(), q.tolist(), float(t[-1]), 1)[:2])
        old, _ = _numpy_normal_equations(t, q, t[-1], 1)
        np.testing.assert_allclose(got, old, rtol=1e-12, atol=1e-12 * np.abs(old).max())


class _NumpyFit:
    """DisturbanceFit.update as it was before fit_polynomial (43a7454), for comparison."""

    def __init__(self, filter_hz):
        self.filter_hz, self.t, self.q, self.var = filter_hz, [], [], None
        self.value = self.rate = self.accel = None

    def update(self, x, t_s):
        self.t.append(t_s)
        self.q.append(np.array(x, float))
        while len(self.t) > 4 and self.t[0] < t_s - 0.5 / self.filter_hz:
            del self.t[0], self.q[0]
        n = len(self.t)
        if n < 3:
            self.value, self.rate, self.accel = np.array(x, float), np.zeros(3), np.zeros(3)
            return None
        order = 2 if n >= 5 else 1
        coef, inv_diag = _numpy_normal_equations(np.array(self.t), np.array(self.q), t_s, order)
        A = np.vander(np.array(self.t) - t_s, order + 1, increasing=True)
        dof, resid2 = n - (order + 1), None
        if dof > 0:
            resid = np.array(self.q) - A @ coef
            var = np.square(resid).sum(0) / dof
            self.var = var if self.var is None else 0.9 * self.var + 0.1 * var
            resid2 = float(resid[-1] @ resid[-1]) / 3
        if self.var is not None:
            se2 = inv_diag[1:, None] * self.var
            b2 = coef[1:] * coef[1:]
            coef[1:] *= b2 / (b2 + 4.0 * se2 + 1e-30)
        self.value, self.rate = coef[0], coef[1]
        self.accel = 2.0 * coef[2] if order == 2 else np.zeros(3)
        return resid2


def test_disturbance_fit_equals_the_former_numpy_fit():
    """DisturbanceFit over a hand-like q* sequence (with jittered frame times, a pause with
    noise only, and a restart of the window) against the former numpy computation: value
    and noise variance to 1e-12 (relative to the largest component), the rate to 1e-10 and
    the acceleration and the returned residual to 1e-9: the former's own round-off, its
    normal equations kept only ~10 digits of the rate and 7-10 of the acceleration (the
    test above; measured here: 2e-11, 5e-11, 2e-11)."""
    rng = np.random.default_rng(13)
    fit, ref = DisturbanceFit(5.0), _NumpyFit(5.0)
    t = 50.0
    for k in range(400):
        t += DT * rng.uniform(0.8, 1.2)
        hand = np.array([0.3 * math.sin(1.3 * t), 0.2 * math.cos(0.7 * t), 0.1 * math.sin(2.1 * t)])
        if 150 <= k < 250:
            hand = np.array([0.1, -0.2, 0.05])                      # holding still: noise only
        x = hand + rng.normal(0.0, 2e-4, 3)
        if k == 300:
            fit.clear()
            ref.t, ref.q = [], []
        r_new, r_old = fit.update(x, t), ref.update(x, t)
        assert (r_new is None) == (r_old is None)
        if r_old is not None:
            assert r_new == pytest.approx(r_old, rel=1e-9)
        for got, old, rtol in ((fit.value, ref.value, 1e-12), (fit.rate, ref.rate, 1e-10),
                               (fit.accel, ref.accel, 1e-9)):
            np.testing.assert_allclose(got, old, rtol=0, atol=rtol * max(np.abs(old).max(), 1e-3))
        if ref.var is not None:
            np.testing.assert_allclose(fit.var, ref.var, rtol=1e-12)
