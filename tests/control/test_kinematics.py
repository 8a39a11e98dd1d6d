"""Value tests for gimbal_vbac.control.kinematics (frames: base 0, end effector e, camera c)."""

import math

import numpy as np
import pytest

from gimbal_vbac.control.kinematics import (
    DH_ALPHA_RAD,
    ee_jacobian_rows,
    Q_HOME_RAD,
    base_to_ee_rotation,
    dh_transform,
    ee_jacobian,
    forward_kinematics,
    homogeneous,
    invert_homogeneous,
    optical_axis,
    rotation_angle,
    rotation_singularity_measure,
    rpy_deg_to_matrix,
    skew,
    so3_exp,
    so3_log,
    vee,
    velocity_twist,
)


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _random_unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _random_q(rng, n, near_lock=False):
    q = rng.uniform(-math.pi, math.pi, size=(n, 3))
    if near_lock:
        q[:, 1] = rng.uniform(-1e-3, 1e-3, size=n)
    return q


# --------------------------------------------------------------------------- SO(3)


def test_skew_is_cross_product_and_vee_inverts_it():
    rng = np.random.default_rng(1)
    v, u = rng.normal(size=(2, 3))
    np.testing.assert_allclose(skew(v) @ u, np.cross(v, u), atol=1e-15)
    np.testing.assert_allclose(vee(skew(v)), v, atol=0)
    np.testing.assert_allclose(skew(v), -skew(v).T, atol=0)


def test_so3_exp_matches_elementary_rotations():
    for ang in (0.3, -1.2, 2.9):
        np.testing.assert_allclose(so3_exp([ang, 0, 0]), _rx(ang), atol=1e-15)
        np.testing.assert_allclose(so3_exp([0, ang, 0]), _ry(ang), atol=1e-15)
        np.testing.assert_allclose(so3_exp([0, 0, ang]), _rz(ang), atol=1e-15)


@pytest.mark.parametrize("theta", [0.0, 1e-12, 1e-9, 1e-6, 9.9e-5, 1.01e-4, 1e-3, 0.5, 1.0,
                                   2.0, 2.49, 2.51, 3.0, math.pi - 1e-4, math.pi - 1e-7])
def test_so3_log_exp_round_trip_random_axes(theta):
    rng = np.random.default_rng(int(theta * 1e6) % 2**32)
    axes = _random_unit(rng, 50)
    rv = theta * axes
    R = so3_exp(rv)
    # Orthonormal to rounding.
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-15)
    back = so3_log(R)
    # Relative accuracy ~1e-15 at every angle (measured <= 7e-16), including the series range.
    np.testing.assert_allclose(back, rv, rtol=0, atol=4e-15 * theta)
    np.testing.assert_allclose(rotation_angle(R), theta, rtol=0, atol=1e-13)
    np.testing.assert_allclose(so3_exp(back), R, atol=1e-14)


def test_so3_small_angle_is_exact_to_rounding():
    # At theta = 1e-9 the closed forms would be wrong at 1e-7 relative (cos(1e-9) == 1);
    # the series must reproduce I + [r]x + [r]x^2 / 2 to rounding.
    r = np.array([3e-10, -4e-10, 1.2e-10])  # |r| = 5.14e-10
    K = skew(r)
    np.testing.assert_allclose(so3_exp(r), np.eye(3) + K + 0.5 * K @ K, rtol=0, atol=1e-18)
    np.testing.assert_allclose(so3_log(so3_exp(r)), r, rtol=1e-9, atol=0)
    np.testing.assert_array_equal(so3_log(np.eye(3)), np.zeros(3))


def test_so3_log_exactly_pi():
    rng = np.random.default_rng(7)
    for n in _random_unit(rng, 50):
        R = np.eye(3) + 2.0 * (np.outer(n, n) - np.eye(3))  # exp(pi n): R = 2 n n^T - I
        r = so3_log(R)
        assert abs(np.linalg.norm(r) - math.pi) < 1e-14
        # Either sign is the same rotation at exactly pi; the axis must be +-n.
        assert abs(abs(r @ n) - math.pi) < 1e-12
        np.testing.assert_allclose(so3_exp(r), R, atol=1e-14)
    for axis in np.eye(3):  # axis-aligned: diagonal picks a single column
        R = so3_exp(math.pi * axis)
        np.testing.assert_allclose(np.abs(so3_log(R)), math.pi * axis, atol=1e-15)


def test_so3_log_near_pi_keeps_sign():
    # pi - 1e-7 about n and about -n are different rotations: the sign must be recovered.
    rng = np.random.default_rng(8)
    theta = math.pi - 1e-7
    for n in _random_unit(rng, 20):
        for sgn in (1.0, -1.0):
            r = so3_log(so3_exp(sgn * theta * n))
            np.testing.assert_allclose(r, sgn * theta * n, atol=1e-12)


def test_rotation_angle_batch_and_scalar():
    Rs = so3_exp(np.array([[0.1, 0, 0], [0, -2.0, 0], [0, 0, 3.1]]))
    np.testing.assert_allclose(rotation_angle(Rs), [0.1, 2.0, 3.1], atol=1e-15)
    assert isinstance(rotation_angle(Rs[0]), float)


def test_rpy_deg_is_intrinsic_zyx():
    yaw, pitch, roll = 30.0, -20.0, 75.0
    expected = _rz(math.radians(yaw)) @ _ry(math.radians(pitch)) @ _rx(math.radians(roll))
    np.testing.assert_allclose(rpy_deg_to_matrix(yaw, pitch, roll), expected, atol=1e-15)
    # Pure yaw of 90 deg maps the child x axis onto the parent y axis.
    np.testing.assert_allclose(rpy_deg_to_matrix(90, 0, 0) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    with pytest.raises(ValueError, match="roll_deg"):
        rpy_deg_to_matrix(0, 0, float("nan"))


# --------------------------------------------------------------------------- SE(3)


def test_homogeneous_inverse():
    rng = np.random.default_rng(3)
    R = so3_exp(rng.normal(size=3))
    t = rng.normal(size=3)
    T = homogeneous(R, t)
    np.testing.assert_allclose(invert_homogeneous(T) @ T, np.eye(4), atol=1e-15)
    np.testing.assert_allclose(invert_homogeneous(T), np.linalg.inv(T), atol=1e-14)


def test_velocity_twist_against_moving_frames():
    """Move frame e with body twist xi_e for +-h and measure the resulting body twist of c
    directly from the poses 0Mc(h) = 0Me(h) eMc (central differences)."""
    cMe = homogeneous(rpy_deg_to_matrix(12.0, -40.0, 95.0), [0.02, -0.015, 0.04])
    eMc = invert_homogeneous(cMe)
    M0e = homogeneous(so3_exp([0.4, -0.3, 1.0]), [0.1, 0.2, -0.05])
    xi_e = np.array([0.3, -0.2, 0.5, 0.7, -1.1, 0.4])  # (v m/s, w rad/s) in e
    h = 1e-6

    def M0c(tau):
        step = homogeneous(so3_exp(xi_e[3:] * tau), xi_e[:3] * tau)
        return M0e @ step @ eMc

    Mp, Mm, M = M0c(h), M0c(-h), M0c(0.0)
    R = M[:3, :3]
    v_c = R.T @ (Mp[:3, 3] - Mm[:3, 3]) / (2 * h)
    w_c = vee(R.T @ (Mp[:3, :3] - Mm[:3, :3]) / (2 * h))
    np.testing.assert_allclose(velocity_twist(cMe) @ xi_e, np.r_[v_c, w_c], atol=1e-9)

    out = np.full((6, 6), np.nan)
    velocity_twist(cMe, out=out)
    np.testing.assert_array_equal(out, velocity_twist(cMe))
    np.testing.assert_array_equal(out[3:, :3], 0.0)


# --------------------------------------------------------------------------- wrist


def test_forward_kinematics_is_the_dh_product():
    """Closed-form 0Te equals 0T1 1T2 2Te from the DH table (alpha2 = +90 deg; the thesis
    prints 1T2 with a sign slip in its third row, its product 0Te agrees with +90 deg)."""
    rng = np.random.default_rng(11)
    L = 0.037
    q = _random_q(rng, 500)
    d = (0.0, 0.0, L)
    T = np.broadcast_to(np.eye(4), (500, 4, 4))
    for i in range(3):
        T = T @ dh_transform(q[:, i], d[i], 0.0, DH_ALPHA_RAD[i])
    np.testing.assert_allclose(forward_kinematics(q, L), T, atol=1e-15)
    np.testing.assert_allclose(dh_transform(0.3, 0, 0, math.pi / 2)[2, :3], [0, 1, 0], atol=1e-15)
    # Rotation: intrinsic z-y'-z'' Euler angles; z_e = (c1 s2, s1 s2, c2); t = L z_e.
    for qi in q[:20]:
        np.testing.assert_allclose(base_to_ee_rotation(qi), _rz(qi[0]) @ _ry(qi[1]) @ _rz(qi[2]),
                                   atol=1e-15)
    c1, s1, c2, s2 = np.cos(q[:, 0]), np.sin(q[:, 0]), np.cos(q[:, 1]), np.sin(q[:, 1])
    z_e = np.stack((c1 * s2, s1 * s2, c2), axis=1)
    Tq = forward_kinematics(q, L)
    np.testing.assert_allclose(Tq[:, :3, 2], z_e, atol=1e-15)
    np.testing.assert_allclose(optical_axis(q), z_e, atol=1e-15)
    np.testing.assert_allclose(Tq[:, :3, 3], L * z_e, atol=1e-15)
    np.testing.assert_allclose(base_to_ee_rotation(q), Tq[:, :3, :3], atol=0)


def test_home_pose_looks_along_base_x():
    T = forward_kinematics(Q_HOME_RAD, 0.03)
    np.testing.assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [0.03, 0, 0], atol=1e-15)


def _fd_jacobian(q, L, h=1e-5):
    """Central-difference eJe: v_e = Re^T dp/dq_i, w_e = vee(Re^T dRe/dq_i) per column."""
    T = forward_kinematics(q, L)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    J = np.empty(q.shape[:-1] + (6, 3))
    for i in range(3):
        dq = np.zeros(3)
        dq[i] = h
        Tp, Tm = forward_kinematics(q + dq, L), forward_kinematics(q - dq, L)
        dp = (Tp[..., :3, 3] - Tm[..., :3, 3]) / (2 * h)
        dR = (Tp[..., :3, :3] - Tm[..., :3, :3]) / (2 * h)
        J[..., :3, i] = np.einsum("...ij,...j->...i", Rt, dp)
        J[..., 3:, i] = vee(Rt @ dR)
    return J


@pytest.mark.parametrize("near_lock", [False, True])
def test_ee_jacobian_matches_finite_differences(near_lock):
    rng = np.random.default_rng(2024 + near_lock)
    n = 1200
    q = _random_q(rng, n, near_lock=near_lock)
    for L in (0.0, 0.045, 0.3):
        err = np.abs(ee_jacobian(q, L) - _fd_jacobian(q, L)).max()
        assert err < 1e-6, f"max |eJe - FD| = {err:.3g} (L={L}, near_lock={near_lock})"


def test_ee_jacobian_out_buffer_and_batch_agree():
    q = np.array([0.2, 1.3, -0.4])
    out = np.full((6, 3), np.nan)
    r = ee_jacobian(q, 0.05, out=out)
    assert r is out
    np.testing.assert_array_equal(out, ee_jacobian(q[None], 0.05)[0])
    with pytest.raises(ValueError, match=r"out must be a float64 ndarray of shape \(6, 3\)"):
        ee_jacobian(q, 0.05, out=np.zeros((3, 6)))


def test_ee_jacobian_of_one_configuration_equals_the_batch_form():
    rng = np.random.default_rng(11)
    for q in _random_q(rng, 200):
        for L in (0.0, 0.03):
            np.testing.assert_allclose(np.array(ee_jacobian_rows(*q.tolist(), L)), ee_jacobian(q, L),
                                       rtol=0, atol=1e-15)


def test_singularity_measure_is_det_of_rotational_block():
    rng = np.random.default_rng(5)
    q = np.concatenate([_random_q(rng, 300), _random_q(rng, 100, near_lock=True)])
    det = np.linalg.det(ee_jacobian(q, 0.05)[:, 3:, :])
    np.testing.assert_allclose(det, -np.sin(q[:, 1]), atol=1e-15)
    np.testing.assert_allclose(rotation_singularity_measure(q), -np.sin(q[:, 1]), atol=0)
    assert rotation_singularity_measure(Q_HOME_RAD) == pytest.approx(-1.0)
    assert rotation_singularity_measure([0.3, 0.0, 0.2]) == 0.0


@pytest.mark.parametrize("bad, match", [
    ([0.0, 1.0], r"q must have shape \(\.\.\., 3,?\)"),
    ([0.0, float("nan"), 0.0], "q must be finite"),
    ([0.0, float("inf"), 0.0], "q must be finite"),
])
def test_rejects_bad_q(bad, match):
    with pytest.raises(ValueError, match=match):
        ee_jacobian(bad, 0.03)
    with pytest.raises(ValueError, match=match):
        forward_kinematics(bad, 0.03)


def test_rejects_bad_matrices():
    with pytest.raises(ValueError, match=r"cMe must have shape \(4, 4\)"):
        velocity_twist(np.eye(3))
    with pytest.raises(ValueError, match="R must be finite"):
        so3_log(np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="L must be finite"):
        ee_jacobian([0, 1, 0], float("nan"))
