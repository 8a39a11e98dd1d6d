"""Value tests for gimbal_vbac.control.ibvs: interaction matrix, damped pseudo-inverse, adaptive
gain, joint-space law, setpoint integration and the kinematic closed loop."""

import math

import numpy as np
import pytest

from gimbal_vbac.control.ibvs import (
    AdaptiveGain,
    damped_ls_step,
    damped_ls_step_eje,
    twist_map,
    inv_spd_small,
    ls_workspace,
    damped_pinv,
    feature_jacobian,
    integrate_setpoint,
    integrate_setpoint_floats,
    integrate_setpoint_unchecked,
    interaction_for,
    interaction_matrix,
    joint_rates,
    simulate_kinematic_loop,
)
from gimbal_vbac.control.kinematics import (
    Q_HOME_RAD,
    ee_jacobian_rows,
    ee_jacobian,
    homogeneous,
    rpy_deg_to_matrix,
    so3_exp,
    velocity_twist,
)

DEG = math.pi / 180.0


def _grid_xy(spread_rad=0.3, n=3):
    a = np.tan(np.linspace(-spread_rad, spread_rad, n))
    xs, ys = np.meshgrid(a, a)
    return np.stack((xs.ravel(), ys.ravel()), axis=1)


# --------------------------------------------------------------------------- interaction


def test_interaction_matrix_known_values_and_row_order():
    xy = np.array([[0.0, 0.0], [0.1, -0.2]])
    L = interaction_matrix(xy, [1.0, 2.0])
    assert L.shape == (4, 6)
    np.testing.assert_allclose(L[0], [-1, 0, 0, 0, -1, 0])
    np.testing.assert_allclose(L[1], [0, -1, 0, 1, 0, 0])
    np.testing.assert_allclose(L[2], [-0.5, 0, 0.05, -0.02, -1.01, -0.2])
    np.testing.assert_allclose(L[3], [0, -0.5, -0.1, 1.04, 0.02, -0.1])
    # Stacked (2N,) input and a scalar depth are accepted.
    np.testing.assert_array_equal(interaction_matrix(xy.ravel(), 2.0), interaction_matrix(xy, [2.0, 2.0]))


def test_interaction_matrix_matches_numerical_projection_derivative():
    """s_dot = L v_c: move the camera with body twist (v, w) for +-h and differentiate the
    projection of fixed points (central differences)."""
    rng = np.random.default_rng(42)
    n = 25
    P = np.column_stack((rng.uniform(-0.6, 0.6, (n, 2)), np.ones(n))) * rng.uniform(0.3, 4.0, (n, 1))
    h = 1e-6
    for _ in range(20):
        xi = rng.normal(size=6)

        def s_at(tau):
            R = so3_exp(xi[3:] * tau)  # camera frame c(tau) in c(0), translation v tau
            Pc = (P - xi[:3] * tau) @ R  # R^T (P - v tau), row-wise
            return Pc[:, :2] / Pc[:, 2:3]

        s_dot_fd = ((s_at(h) - s_at(-h)) / (2 * h)).ravel()
        L = interaction_matrix(P[:, :2] / P[:, 2:3], P[:, 2])
        np.testing.assert_allclose(L @ xi, s_dot_fd, atol=1e-8)


def test_interaction_matrix_out_buffer_and_validation():
    xy = _grid_xy()
    out = np.full((18, 6), np.nan)
    assert interaction_matrix(xy, 1.5, out=out) is out
    np.testing.assert_array_equal(out, interaction_matrix(xy, 1.5))
    with pytest.raises(ValueError, match=r"out must be a float64 ndarray of shape \(18, 6\)"):
        interaction_matrix(xy, 1.0, out=np.zeros((9, 6)))
    with pytest.raises(ValueError, match=r"xy_norm must have shape \(N, 2\)"):
        interaction_matrix(np.zeros((3, 3)), 1.0)
    with pytest.raises(ValueError, match="xy_norm must be finite"):
        interaction_matrix([[0.0, np.nan]], 1.0)
    with pytest.raises(ValueError, match=r"depth_m must have shape \(9,\)"):
        interaction_matrix(xy, np.ones(4))
    with pytest.raises(ValueError, match="depth_m must be > 0"):
        interaction_matrix(xy, 0.0)


def test_interaction_for_choices():
    s = _grid_xy() + 0.02
    s_star = _grid_xy()
    Lc = interaction_matrix(s, 0.8)
    Ld = interaction_matrix(s_star, 0.8)
    np.testing.assert_array_equal(interaction_for("current", s, s_star, 0.8), Lc)
    np.testing.assert_array_equal(interaction_for("desired", s, s_star, 0.8), Ld)
    np.testing.assert_allclose(interaction_for("mean", s.ravel(), s_star.ravel(), 0.8), 0.5 * (Lc + Ld),
                               atol=1e-16)
    np.testing.assert_array_equal(interaction_for("desired", s, s_star, 0.8, depth_star_m=2.0),
                                  interaction_matrix(s_star, 2.0))
    with pytest.raises(ValueError, match="choice must be one of"):
        interaction_for("average", s, s_star, 1.0)
    with pytest.raises(ValueError, match="s_star must have the shape of s"):
        interaction_for("mean", s, s_star[:4], 1.0)


# --------------------------------------------------------------------------- pinv


def _svd_damped(J, mu):
    U, sig, Vt = np.linalg.svd(J, full_matrices=False)
    return Vt.T @ np.diag(sig / (sig**2 + mu**2)) @ U.T


@pytest.mark.parametrize("shape", [(18, 3), (3, 18), (6, 6)])
def test_damped_pinv_equals_svd_formula(shape):
    rng = np.random.default_rng(sum(shape))
    J = rng.normal(size=shape)
    # 1e-9 takes the SVD path (damping too small to bound the normal equations).
    for mu in (1e-9, 1e-3, 0.1, 2.0):
        np.testing.assert_allclose(damped_pinv(J, mu), _svd_damped(J, mu), atol=1e-12)
    np.testing.assert_allclose(damped_pinv(J, 0.0), np.linalg.pinv(J), atol=1e-14)


@pytest.mark.parametrize("choice", ["current", "desired", "mean"])
def test_damped_ls_step_equals_explicit_pinv_times_error(choice):
    """The control laws' fused J^+ e equals damped_pinv(L_hat cVe eJe) @ e for random poses,
    mounts, depths and point counts, on both branches (normal equations and SVD)."""
    rng = np.random.default_rng(len(choice))
    work = ls_workspace(0)
    for _ in range(60):
        n = int(rng.integers(3, 250))
        s = rng.uniform(-0.6, 0.6, (n, 2))
        s_star = s + rng.normal(0.0, 0.05, (n, 2))
        q = np.array([rng.uniform(-1.5, 1.5), rng.uniform(0.2, 2.9), rng.uniform(-1.5, 1.5)])
        cVe = velocity_twist(homogeneous(rpy_deg_to_matrix(*rng.uniform(-180, 180, 3)),
                                         rng.normal(0.0, 0.05, 3)))
        eJe = ee_jacobian(q, 0.03)
        z = rng.uniform(0.5, 5.0)
        e = (s - s_star).reshape(-1)
        work = ls_workspace(n) if rng.random() < 0.5 else work   # reused or wrong-size scratch
        for mu in (0.0, 1e-9, 0.01, 1.0):       # 0 and 1e-9 take the SVD branch
            expected = damped_pinv(feature_jacobian(interaction_for(choice, s, s_star, z),
                                                    cVe, eJe), mu) @ e
            got = damped_ls_step(s, s_star, choice, 1.0 / z, cVe @ eJe, mu, work)
            np.testing.assert_allclose(got, expected, rtol=1e-10,
                                       atol=1e-12 * np.abs(expected).max())


def _former_damped_ls_step(s, s_star, choice, inv_z, M, mu):
    """damped_ls_step as it was before the (13, N) workspace (git 8cfe40a): the monomials B
    (6, N) row by row, P = B^T [B ex ey], J^T J and J^T e from [Cx; Cy] = T M, the damped
    3x3 inverse by cofactors (the SVD branch is shared code and left out)."""
    n = s.shape[0]
    X = np.empty((8, n))
    X[0] = 1.0
    st, sdt = s.T, s_star.T
    if choice == "mean":
        np.add(st, sdt, out=X[1:3])
        np.multiply(st[0], st[1], out=X[3])
        X[3] += sdt[0] * sdt[1]
        np.multiply(st, st, out=X[4:6])
        X[4:6] += sdt * sdt
        X[1:6] *= 0.5
    else:
        pts = st if choice == "current" else sdt
        X[1:3] = pts
        np.multiply(pts[0], pts[1], out=X[3])
        np.multiply(pts, pts, out=X[4:6])
    np.subtract(st, sdt, out=X[6:8])
    P = X[:6] @ X.T
    T = np.zeros((12, 6))
    T[0, 0], T[0, 4], T[1, 2], T[2, 5], T[3, 3], T[4, 4] = -inv_z, -1.0, inv_z, 1.0, 1.0, -1.0
    T[6, 1], T[6, 3], T[7, 5], T[8, 2], T[9, 4], T[11, 3] = -inv_z, 1.0, -1.0, inv_z, -1.0, 1.0
    C = T @ M
    JtJ = C.T @ (P[:, :6] @ C.reshape(2, 6, 3)).reshape(12, 3)
    Jte = C.T @ P[:, 6:8].T.reshape(12)
    JtJ.flat[::4] += mu * mu
    return inv_spd_small(JtJ) @ Jte


@pytest.mark.parametrize("choice", ["current", "desired", "mean"])
def test_damped_ls_step_equals_its_former_form(choice):
    """The workspace form (one product for [B e], one Gram, D_k^T H D_k, floats for the 3x3
    solve) against the former one kept above, on random poses, mounts, depths, dampings and
    point counts: equal to 1e-12 relative (normwise)."""
    rng = np.random.default_rng(7 + len(choice))
    for _ in range(200):
        n = int(rng.integers(3, 250))
        s = rng.uniform(-0.6, 0.6, (n, 2))
        s_star = s + rng.normal(0.0, 0.05, (n, 2))
        q = np.array([rng.uniform(-1.5, 1.5), rng.uniform(0.2, 2.9), rng.uniform(-1.5, 1.5)])
        cVe = velocity_twist(homogeneous(rpy_deg_to_matrix(*rng.uniform(-180, 180, 3)),
                                         rng.normal(0.0, 0.05, 3)))
        M = cVe @ ee_jacobian(q, 0.03)
        z = rng.uniform(0.5, 5.0)
        mu = float(rng.choice([1e-3, 0.01, 0.1, 1.0]))
        expected = _former_damped_ls_step(s, s_star, choice, 1.0 / z, M, mu)
        got = damped_ls_step(s, s_star, choice, 1.0 / z, M, mu, ls_workspace(n))
        np.testing.assert_allclose(got, expected, rtol=1e-12,
                                   atol=1e-12 * np.abs(expected).max())


def test_inv_spd_small_matches_numpy():
    rng = np.random.default_rng(2)
    for n in (2, 3):
        for _ in range(50):
            B = rng.normal(size=(n + 3, n))
            A = B.T @ B
            np.testing.assert_allclose(inv_spd_small(A), np.linalg.inv(A), rtol=1e-9,
                                       atol=1e-12)


def test_damped_pinv_bounded_and_finite_as_sigma_goes_to_zero():
    rng = np.random.default_rng(9)
    U, _ = np.linalg.qr(rng.normal(size=(18, 3)))
    V, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    mu = 0.05
    for smallest in (1e-3, 1e-9, 1e-15, 0.0):
        J = U @ np.diag([3.0, 1.0, smallest]) @ V.T
        P = damped_pinv(J, mu)
        assert np.all(np.isfinite(P))
        assert np.linalg.norm(P, 2) <= 1.0 / (2.0 * mu) + 1e-12
        # The near-singular direction gets sigma/(sigma^2 + mu^2) -> 0, not 1/sigma.
        assert np.linalg.norm(P @ U[:, 2]) == pytest.approx(smallest / (smallest**2 + mu**2), abs=1e-9)


def test_damped_pinv_validation():
    with pytest.raises(ValueError, match="damping must be >= 0"):
        damped_pinv(np.eye(3), -0.1)
    with pytest.raises(ValueError, match="damping must be finite"):
        damped_pinv(np.eye(3), float("nan"))
    with pytest.raises(ValueError, match=r"J must have shape \(N, N\)"):
        damped_pinv(np.ones(3), 0.1)


# --------------------------------------------------------------------------- gain


def test_adaptive_gain_matches_visp_formula_for_defaults():
    g = AdaptiveGain()
    lam0, lam_inf, slope = 1.666, 0.1666, 1.666  # ViSP DEFAULT_LAMBDA_ZERO/INFINITY/SLOPE
    assert (g.lambda0, g.lambda_inf, g.slope) == (lam0, lam_inf, slope)
    for x in (0.0, 0.1, 1.0, 10.0):
        expected = (lam0 - lam_inf) * math.exp(-slope * x / (lam0 - lam_inf)) + lam_inf
        assert g(x) == pytest.approx(expected, rel=1e-15)
    # Written-out numbers: 1.4994 * exp(-1.111111... x) + 0.1666.
    assert g(1.0) == pytest.approx(1.4994 * math.exp(-1.666 / 1.4994) + 0.1666, rel=1e-15)
    assert g(1.0) == pytest.approx(0.66019, abs=1e-5)
    assert g(0.0) == lam0
    assert g(1e3) == pytest.approx(lam_inf, abs=1e-15)
    h = 1e-8
    assert (g(h) - g(0.0)) / h == pytest.approx(-slope, abs=1e-6)
    # The vector form uses the infinity norm of e.
    assert g.for_error([0.1, -0.5, 0.2]) == g(0.5)


def test_adaptive_gain_constant_and_validation():
    g = AdaptiveGain(0.5, 0.5, 3.0)  # lambda0 == lambda_inf: constant, no division by zero
    assert g.is_constant and g(0.0) == g(7.0) == 0.5
    assert AdaptiveGain.constant(0.7)(123.0) == 0.7
    with pytest.raises(ValueError, match="lambda_inf must be > 0"):
        AdaptiveGain(1.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="lambda0 must be >= lambda_inf"):
        AdaptiveGain(0.1, 1.0, 1.0)
    zero_slope = AdaptiveGain(1.0, 0.1, 0.0)  # constant lambda0, as ViSP
    assert zero_slope.is_constant and zero_slope(5.0) == 1.0
    assert not AdaptiveGain().is_constant
    with pytest.raises(ValueError, match="slope must be >= 0"):
        AdaptiveGain(1.0, 0.1, -1.0)
    with pytest.raises(ValueError, match="lambda0 must be finite"):
        AdaptiveGain(float("inf"), 0.1, 1.0)
    with pytest.raises(ValueError, match="x must be >= 0"):
        AdaptiveGain()(-1.0)


# --------------------------------------------------------------------------- law


def _scene(q, L=0.03, cMe=None, depth=1.0):
    cMe = np.eye(4) if cMe is None else cMe
    Lh = interaction_matrix(_grid_xy(), depth)
    return Lh, velocity_twist(cMe), ee_jacobian(q, L)


def test_joint_rates_sign_and_value():
    """For a small joint offset dq the error is e ~ J dq, and the law must command
    q_dot = -lambda dq (towards the goal, at rate lambda)."""
    q = np.array([0.2, 1.4, -0.3])
    Lh, cVe, eJe = _scene(q)
    J = feature_jacobian(Lh, cVe, eJe)
    dq = np.array([1e-3, -2e-3, 0.5e-3])
    res = joint_rates(J @ dq, Lh, cVe, eJe, 0.7, 0.0)
    np.testing.assert_allclose(res.q_dot_rad_s, -0.7 * dq, atol=1e-15)
    np.testing.assert_allclose(res.feature_jacobian, Lh @ cVe @ eJe, atol=1e-15)
    np.testing.assert_allclose(res.feature_jacobian_pinv, np.linalg.pinv(J), atol=1e-12)
    assert res.gain == 0.7
    ad = AdaptiveGain()
    assert joint_rates(J @ dq, Lh, cVe, eJe, ad, 0.0).gain == ad.for_error(J @ dq)


def test_joint_rates_validation():
    q = np.array([0.2, 1.4, -0.3])
    Lh, cVe, eJe = _scene(q)
    e = np.zeros(18)
    with pytest.raises(ValueError, match=r"L_hat must have shape \(16, 6\)"):
        joint_rates(e[:16], Lh, cVe, eJe, 1.0, 0.01)
    with pytest.raises(ValueError, match="e must be finite"):
        joint_rates(np.full(18, np.nan), Lh, cVe, eJe, 1.0, 0.01)
    with pytest.raises(ValueError, match=r"eJe must have shape \(6, 3\)"):
        joint_rates(e, Lh, cVe, eJe.T, 1.0, 0.01)
    with pytest.raises(ValueError, match=r"gain must be > 0"):
        joint_rates(e, Lh, cVe, eJe, 0.0, 0.01)


@pytest.mark.parametrize("q2", [1e-9, 0.0])
def test_joint_rates_bounded_at_gimbal_lock(q2):
    """At q2 -> 0 axes 1 and 3 align and J's smallest singular value ~ q2. With damping mu
    the command obeys |q_dot| <= lambda |e| / (2 mu); undamped it explodes (q2 = 1e-9)."""
    q = np.array([0.3, q2, -0.2])
    Lh, cVe, eJe = _scene(q, L=0.04)
    e = np.random.default_rng(3).normal(scale=0.02, size=18)
    lam, mu = 1.0, 0.05
    q_dot = joint_rates(e, Lh, cVe, eJe, lam, mu).q_dot_rad_s
    assert np.all(np.isfinite(q_dot))
    assert np.linalg.norm(q_dot) <= lam * np.linalg.norm(e) / (2 * mu)
    if q2 != 0.0:
        undamped = joint_rates(e, Lh, cVe, eJe, lam, 0.0).q_dot_rad_s
        assert np.linalg.norm(undamped) > 1e4 * np.linalg.norm(q_dot)


# --------------------------------------------------------------------------- setpoints


def test_integrate_setpoint_scales_speed_preserving_direction():
    q = np.array([0.0, 1.5, 0.0])
    qd = np.array([10.0, -1.0, 0.0])
    lo, hi = np.full(3, -1.5), np.full(3, 3.0)
    q_new, at = integrate_setpoint(q, qd, 0.01, lo, hi, 2.0)
    np.testing.assert_allclose(q_new, q + 0.01 * np.array([2.0, -0.2, 0.0]), atol=1e-15)
    assert not at.any()
    # Per-joint limits: joint 2 is the binding one (0.1 / 1.0 < 2 / 10).
    q_new, _ = integrate_setpoint(q, qd, 0.01, lo, hi, [2.0, 0.1, 1.0])
    np.testing.assert_allclose(q_new, q + 0.01 * 0.1 * np.array([10.0, -1.0, 0.0]), atol=1e-15)
    # Below the speed limit nothing changes; inputs are not modified.
    q_new, _ = integrate_setpoint(q, [0.1, 0.2, -0.3], 0.02, lo, hi, 2.0)
    np.testing.assert_allclose(q_new, q + 0.02 * np.array([0.1, 0.2, -0.3]), atol=1e-15)
    np.testing.assert_array_equal(q, [0.0, 1.5, 0.0])


def test_integrate_setpoint_clamps_to_limits_and_flags():
    lo, hi = np.array([-1.0, 0.2, -1.5]), np.array([1.0, 2.9, 1.5])
    q = np.array([0.99, 0.21, 0.0])
    q_new, at = integrate_setpoint(q, [1.0, -1.0, 0.5], 0.05, lo, hi, 5.0)
    np.testing.assert_allclose(q_new, [1.0, 0.2, 0.025], atol=1e-15)
    np.testing.assert_array_equal(at, [True, True, False])
    # Moving back off the limit clears the flag.
    q_new, at = integrate_setpoint(q_new, [-1.0, 1.0, 0.0], 0.05, lo, hi, 5.0)
    np.testing.assert_array_equal(at, [False, False, False])


@pytest.mark.parametrize("kwargs, match", [
    (dict(dt_s=0.0), "dt_s must be > 0"),
    (dict(max_speed_rad_s=[1.0, 0.0, 1.0]), "max_speed_rad_s must be > 0"),
    (dict(lower_rad=[0.0, 0.0, 2.0]), "lower_rad must be < upper_rad"),
    (dict(q_dot_rad_s=[0.0, np.inf, 0.0]), "q_dot_rad_s must be finite"),
    (dict(q_cmd_rad=[0.0, 0.0]), r"q_cmd_rad must have shape \(3,\)"),
])
def test_integrate_setpoint_validation(kwargs, match):
    args = dict(q_cmd_rad=[0.0, 1.0, 0.0], q_dot_rad_s=[0.0, 0.0, 0.0], dt_s=0.02,
                lower_rad=[-1.0, 0.1, -1.0], upper_rad=[1.0, 3.0, 1.0], max_speed_rad_s=5.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        integrate_setpoint(**args)


# --------------------------------------------------------------------------- closed loop


@pytest.mark.parametrize("offset_deg", [(20, 0, 0), (0, 20, 0), (0, 0, 20), (20, 20, 20), (-20, 15, -20)])
def test_kinematic_loop_converges(offset_deg):
    res = simulate_kinematic_loop(np.deg2rad(offset_deg), n_steps=500, dt_s=1 / 45, gain=1.0,
                                  damping=0.01, wrist_offset_m=0.03)
    assert res.rotation_error_deg[0] >= 19.9
    assert res.rotation_error_deg[-1] < 0.01
    assert res.feature_error[-1] < 1e-3 * res.feature_error[0]
    np.testing.assert_allclose(res.q_rad[-1], Q_HOME_RAD, atol=0.01 * DEG)


@pytest.mark.parametrize("interaction", ["desired", "mean"])
def test_kinematic_loop_converges_with_other_interaction_choices(interaction):
    res = simulate_kinematic_loop(np.deg2rad([20, 20, 20]), n_steps=500, interaction=interaction,
                                  gain=AdaptiveGain())
    assert res.rotation_error_deg[-1] < 0.01


def _log_slope(t, y):
    return -np.polyfit(t, np.log(y), 1)[0]


def test_kinematic_loop_convergence_rate_is_lambda():
    """Near the goal e is in the range of J, so e_dot = -lambda J J^+ e = -lambda e: the
    log-slope of |e| (and of the rotation error) is lambda. Euler steps give exactly
    -ln(1 - lambda dt) / dt, 0.04 % above lambda for dt = 1 ms."""
    lam, dt = 0.8, 1e-3
    res = simulate_kinematic_loop(np.deg2rad([20, -20, 20]), n_steps=4000, dt_s=dt, gain=lam,
                                  damping=0.0)
    tail = res.t_s >= 2.0
    rate_e = _log_slope(res.t_s[tail], res.feature_error[tail])
    rate_rot = _log_slope(res.t_s[tail], res.rotation_error_deg[tail])
    assert rate_e == pytest.approx(lam, rel=0.05)
    assert rate_rot == pytest.approx(lam, rel=0.05)
    assert rate_e == pytest.approx(-math.log(1 - lam * dt) / dt, rel=1e-3)
    # At the real frame rate the per-frame error ratio is 1 - lambda dt.
    dt = 1 / 45
    res = simulate_kinematic_loop(np.deg2rad([5, 5, 5]), n_steps=300, dt_s=dt, gain=lam, damping=0.0)
    ratio = res.feature_error[-1] / res.feature_error[-2]
    assert ratio == pytest.approx(1 - lam * dt, abs=1e-4)


def test_depth_estimate_irrelevant_without_translation():
    """With L = 0 and a camera mounted at the wrist centre (cMe a pure rotation) the camera
    only rotates about its optical centre: cVe eJe has zero translational rows, so J only
    involves the depth-free rotational columns of L, and the whole closed-loop trajectory
    is the same for any depth estimate (and any true depth)."""
    cMe = homogeneous(rpy_deg_to_matrix(3.0, -2.0, 90.0), [0.0, 0.0, 0.0])
    q = np.array([0.1, 1.2, -0.4])
    V = velocity_twist(cMe) @ ee_jacobian(q, 0.0)
    np.testing.assert_array_equal(V[:3], 0.0)
    runs = [simulate_kinematic_loop(np.deg2rad([20, -15, 20]), n_steps=200, wrist_offset_m=0.0,
                                    cMe=cMe, depth_estimate_m=z)
            for z in (0.5, 1.0, 5.0)]
    for r in runs[1:]:
        np.testing.assert_allclose(r.q_rad, runs[0].q_rad, atol=1e-12)
        np.testing.assert_allclose(r.q_dot_rad_s, runs[0].q_dot_rad_s, atol=1e-12)


def test_depth_estimate_couples_with_wrist_offset_but_goal_is_unchanged():
    """With L != 0 turning the wrist translates the camera by ~L per rad, and the image
    motion of that translation scales with L/Z: q_dot depends on the depth estimate (by
    O(L/Z)). The equilibrium e = 0 does not, so every estimate still converges."""
    L = 0.05
    q_dots = []
    for z in (0.5, 1.0, 5.0):
        r = simulate_kinematic_loop(np.deg2rad([20, -15, 20]), n_steps=600, wrist_offset_m=L,
                                    depth_estimate_m=z)
        assert r.rotation_error_deg[-1] < 0.01
        q_dots.append(r.q_dot_rad_s[0])
    rel = np.linalg.norm(q_dots[0] - q_dots[2]) / np.linalg.norm(q_dots[1])
    assert 1e-3 < rel < 0.5


def test_integrate_setpoint_floats_is_the_array_form_bit_for_bit():
    """The feed-forward law's float form against integrate_setpoint_unchecked: the same bits,
    within the speed limit, scaled to it, and clipped at the joint limits."""
    rng = np.random.default_rng(21)
    lo, hi = np.radians([-170.0, 15.0, -90.0]), np.radians([170.0, 165.0, 90.0])
    vmax = np.radians([600.0, 600.0, 400.0])
    for _ in range(2000):
        q = rng.uniform(lo, hi)
        qd = rng.normal(0.0, 8.0, 3) * rng.choice([0.01, 1.0, 3.0])    # rad/s, some > vmax
        dt = float(rng.uniform(0.005, 0.5))                             # s (long: limits hit)
        q_new, at_limit = integrate_setpoint_unchecked(q, qd, dt, lo, hi, vmax)
        f_new, f_lim = integrate_setpoint_floats(q.tolist(), qd.tolist(), dt, lo.tolist(),
                                                 hi.tolist(), vmax.tolist())
        np.testing.assert_array_equal(np.array(f_new), q_new)
        np.testing.assert_array_equal(np.array(f_lim), at_limit)


@pytest.mark.parametrize("choice", ["current", "desired", "mean"])
def test_damped_ls_step_eje_equals_damped_ls_step(choice):
    """The core's form (cVe folded into the cached map, eJe written as rows) against
    damped_ls_step with M = cVe eJe: 1e-12 relative, on both branches (mu 0: SVD)."""
    rng = np.random.default_rng(31 + len(choice))
    for _ in range(150):
        n = int(rng.integers(3, 250))
        s = rng.uniform(-0.6, 0.6, (n, 2))
        s_star = s + rng.normal(0.0, 0.05, (n, 2))
        q = np.array([rng.uniform(-1.5, 1.5), rng.uniform(0.2, 2.9), rng.uniform(-1.5, 1.5)])
        cVe = velocity_twist(homogeneous(rpy_deg_to_matrix(*rng.uniform(-180, 180, 3)),
                                         rng.normal(0.0, 0.05, 3)))
        inv_z = 1.0 / rng.uniform(0.5, 5.0)
        tmap = twist_map(inv_z, cVe)
        for mu in (0.0, 0.01, 1.0):
            expected = damped_ls_step(s, s_star, choice, inv_z, cVe @ ee_jacobian(q, 0.03), mu)
            got = damped_ls_step_eje(s, s_star, choice, inv_z, tmap, cVe,
                                     ee_jacobian_rows(*q.tolist(), 0.03), mu, ls_workspace(n))
            np.testing.assert_allclose(got, expected, rtol=1e-12,
                                       atol=1e-12 * np.abs(expected).max())
