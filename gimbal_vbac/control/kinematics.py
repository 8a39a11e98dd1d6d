"""Rigid-body maths and wrist kinematics for the yaw-pitch-roll gimbal.

Pure functions on numpy arrays: no I/O, no global state.

Frames
------
- ``0``: base frame of the gimbal (fixed to the gimbal body, which may itself move).
- ``e``: end-effector frame, the last DH frame; its z axis is the optical axis direction.
- ``c``: camera frame (OpenCV convention: x right, y down, z forward), rigidly attached to
  ``e`` through a fixed calibration transform ``cMe`` (pose of ``e`` expressed in ``c``).

Notation: ``aRb`` / ``aMb`` is the rotation / homogeneous transform that maps coordinates
expressed in frame ``b`` into frame ``a`` (so ``aMb`` is the pose of ``b`` in ``a``).
Angles are radians unless a name ends in ``_deg``; lengths are metres. Twists and velocity
screws are ordered ``(vx, vy, vz, wx, wy, wz)`` in m/s and rad/s.

Wrist (docs/control.md, thesis eq. 4.1-4.6): three revolute joints with the standard DH table

    joint 1: theta=q1, d=0, a=0, alpha=-90 deg
    joint 2: theta=q2, d=0, a=0, alpha=+90 deg
    joint 3: theta=q3, d=L, a=0, alpha=0

which makes ``0Re = Rz(q1) Ry(q2) Rz(q3)`` (intrinsic z-y'-z'' Euler angles) and puts the
optical axis at ``z_e = (c1 s2, s1 s2, c2)`` in the base frame. ``L`` is the distance from
the wrist centre (where the three joint axes meet) to the end-effector origin along z_e.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "DH_ALPHA_RAD",
    "Q_HOME_RAD",
    "skew",
    "vee",
    "so3_exp",
    "so3_log",
    "rotation_angle",
    "rpy_deg_to_matrix",
    "homogeneous",
    "invert_homogeneous",
    "velocity_twist",
    "dh_transform",
    "base_to_ee_rotation",
    "forward_kinematics",
    "optical_axis",
    "ee_jacobian",
    "rotation_singularity_measure",
]

#: DH link twists alpha_i (rad) of the three joints, in order (see the module docstring).
DH_ALPHA_RAD = (-0.5 * math.pi, 0.5 * math.pi, 0.0)

#: Home pose (rad): camera horizontal, looking along base +x. q2 = 90 deg keeps the wrist
#: as far as possible from the gimbal-lock singularity at q2 = 0.
Q_HOME_RAD = (0.0, 0.5 * math.pi, 0.0)

# Below this rotation angle (rad) so3_exp/so3_log switch to Taylor series. The truncated
# series error is O(theta^6) ~ 1e-24 here, while the closed forms lose relative precision
# like eps/theta^2 as theta -> 0.
_SMALL_ANGLE_RAD = 1e-4

# Above this angle (rad) so3_log recovers the axis from the symmetric part of R. The
# general formula divides vee(R) by sin(theta), which amplifies rounding by 1/sin(theta);
# the symmetric part (1 - cos theta) n n^T is well conditioned there (1 - cos > 1.8).
_NEAR_PI_RAD = 2.5


# --------------------------------------------------------------------------- validation


def _as_finite(name: str, value, shape: tuple, *, batch: bool = False) -> np.ndarray:
    """Return ``value`` as a float64 array, checking trailing ``shape`` and finiteness.

    ``shape`` entries of ``None`` match any size. With ``batch=True`` any leading
    dimensions are accepted in front of ``shape``. Raises ValueError naming ``name``.
    """
    arr = np.asarray(value, dtype=np.float64)
    nd = len(shape)
    if batch:
        ok = arr.ndim >= nd and all(
            want is None or got == want for got, want in zip(arr.shape[arr.ndim - nd :], shape)
        )
    else:
        ok = arr.ndim == nd and all(want is None or got == want for got, want in zip(arr.shape, shape))
    if not ok:
        expected = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if nd == 1 else "") + ")"
        if batch:
            expected = "(..., " + expected[1:]
        raise ValueError(f"{name} must have shape {expected}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got non-finite values")
    return arr


def _check_out(name: str, out, shape: tuple) -> np.ndarray:
    """Check a caller-provided output buffer (exact shape, float64, writeable)."""
    if not isinstance(out, np.ndarray) or out.shape != tuple(shape) or out.dtype != np.float64:
        got = (out.shape, out.dtype) if isinstance(out, np.ndarray) else type(out).__name__
        raise ValueError(f"{name} must be a float64 ndarray of shape {tuple(shape)}, got {got}")
    if not out.flags.writeable:
        raise ValueError(f"{name} must be writeable")
    return out


def _finite_scalar(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real scalar, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x}")
    return x


# --------------------------------------------------------------------------- SO(3)


def skew(v) -> np.ndarray:
    """Skew-symmetric matrix [v]x with ``[v]x @ u == cross(v, u)``.

    v: (..., 3) -> (..., 3, 3). Units follow v.
    """
    v = _as_finite("v", v, (3,), batch=True)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def _vee_unchecked(m: np.ndarray) -> np.ndarray:
    # vee of the skew-symmetric part (M - M^T)/2; equals plain vee when M is skew.
    return 0.5 * np.stack(
        (m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]),
        axis=-1,
    )


def vee(m) -> np.ndarray:
    """Inverse of :func:`skew`, applied to the skew-symmetric part (M - M^T)/2 of M.

    m: (..., 3, 3) -> (..., 3). For a rotation R of angle theta about unit axis n,
    ``vee(R) == sin(theta) * n``.
    """
    return _vee_unchecked(_as_finite("m", m, (3, 3), batch=True))


def so3_exp(rotvec) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues' formula).

    rotvec: (..., 3) axis * angle in rad -> (..., 3, 3).
    R = I + A [r]x + B [r]x^2 with A = sin(t)/t, B = (1 - cos t)/t^2, t = |r|; Taylor
    series for t < 1e-4 so the result is exact to rounding down to t = 0.
    """
    r = _as_finite("rotvec", rotvec, (3,), batch=True)
    theta = np.linalg.norm(r, axis=-1)
    small = theta < _SMALL_ANGLE_RAD
    th2 = theta * theta
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, np.sin(safe) / safe)
    # (1 - cos t)/t^2 written as 2 sin^2(t/2)/t^2: no cancellation for small t.
    half = np.sin(0.5 * safe) / safe
    b = np.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, 2.0 * half * half)
    k = skew(r)
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def rotation_angle(R) -> np.ndarray | float:
    """Rotation angle of R in [0, pi] (rad).

    Uses atan2(|vee(R)|, (tr R - 1)/2): accurate near 0 and near pi, where acos of the
    trace alone loses half the digits. R: (..., 3, 3) -> (...) (a float for a single R).
    """
    R = _as_finite("R", R, (3, 3), batch=True)
    return _rotation_angle_unchecked(R)


def _rotation_angle_unchecked(R: np.ndarray):
    s = np.linalg.norm(_vee_unchecked(R), axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    ang = np.arctan2(s, c)
    return float(ang) if np.ndim(ang) == 0 else ang


def so3_log(R) -> np.ndarray:
    """Rotation vector (axis * angle, rad, angle in [0, pi]) of a rotation matrix.

    R: (..., 3, 3) -> (..., 3). Robust at both ends:
    - theta ~ 0: r = vee(R) * theta / sin(theta) with a Taylor series for the ratio;
    - theta ~ pi: sin(theta) -> 0, so the axis comes from the symmetric part
      (R + R^T)/2 - cos(theta) I = (1 - cos theta) n n^T (column of the largest
      diagonal entry, which is >= 1/3 of the trace), and the sign of n from the skew
      part vee(R) = sin(theta) n. At theta == pi both signs are the same rotation.
    The input is assumed to be a rotation matrix (orthonormal, det +1, to rounding).
    """
    R = _as_finite("R", R, (3, 3), batch=True)
    theta = np.asarray(_rotation_angle_unchecked(R), dtype=np.float64)
    w = _vee_unchecked(R)  # sin(theta) * n

    # General and small-angle branch: r = w * theta / sin(theta).
    small = theta < _SMALL_ANGLE_RAD
    sin_t = np.sin(theta)
    safe_sin = np.where(small | (sin_t == 0.0), 1.0, sin_t)
    th2 = theta * theta
    ratio = np.where(small, 1.0 + th2 / 6.0 + 7.0 * th2 * th2 / 360.0, theta / safe_sin)
    r = w * ratio[..., None]

    near_pi = theta > _NEAR_PI_RAD
    if np.any(near_pi):
        Rn = R[near_pi]
        tn = theta[near_pi]
        wn = w[near_pi]
        sym = 0.5 * (Rn + np.swapaxes(Rn, -1, -2)) - np.cos(tn)[:, None, None] * np.eye(3)
        k = np.argmax(np.diagonal(sym, axis1=-2, axis2=-1), axis=-1)
        col = np.take_along_axis(sym, k[:, None, None], axis=-1)[..., 0]  # (M, 3)
        n = col / np.linalg.norm(col, axis=-1, keepdims=True)
        sign = np.where(np.einsum("...i,...i->...", n, wn) < 0.0, -1.0, 1.0)
        r[near_pi] = (sign * tn)[:, None] * n
    return r


def rpy_deg_to_matrix(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Rotation from intrinsic z-y'-x'' angles in degrees: R = Rz(yaw) Ry(pitch) Rx(roll).

    Rotate first about z by yaw, then about the new y by pitch, then about the newest x by
    roll. The result maps vectors expressed in the rotated (child) frame into the parent
    frame; used for the rotation part cRe of the camera mounting transform cMe (the columns
    of cRe are the end-effector axes expressed in the camera frame). Returns (3, 3).
    """
    angles = np.deg2rad([
        _finite_scalar("yaw_deg", yaw_deg),
        _finite_scalar("pitch_deg", pitch_deg),
        _finite_scalar("roll_deg", roll_deg),
    ])
    cy, cp, cr = np.cos(angles)
    sy, sp, sr = np.sin(angles)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


# --------------------------------------------------------------------------- SE(3)


def homogeneous(R, t) -> np.ndarray:
    """4x4 homogeneous transform [[R, t], [0, 1]] from R (3, 3) and t (3,) in metres."""
    R = _as_finite("R", R, (3, 3))
    t = _as_finite("t", t, (3,))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_homogeneous(T) -> np.ndarray:
    """Inverse of a rigid transform: [[R^T, -R^T t], [0, 1]] (thesis eq. 4.5).

    T: (..., 4, 4) -> (..., 4, 4). Exact for rigid transforms, cheaper and better
    conditioned than a general matrix inverse.
    """
    T = _as_finite("T", T, (4, 4), batch=True)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def velocity_twist(cMe, out: np.ndarray | None = None) -> np.ndarray:
    """Velocity twist matrix cVe (6, 6) = [[cRe, [cte]x cRe], [0, cRe]].

    Maps the velocity screw of the rigid body carrying both frames, expressed at and in e,
    ``(v_e, w_e)``, to the same motion expressed at and in c:
    ``w_c = cRe w_e``, ``v_c = cRe v_e + cte x (cRe w_e)``. cMe: (4, 4), translation in m.
    """
    cMe = _as_finite("cMe", cMe, (4, 4))
    if out is None:
        out = np.zeros((6, 6))
    else:
        _check_out("out", out, (6, 6))
        out[3:, :3] = 0.0
    R = cMe[:3, :3]
    t = cMe[:3, 3]
    out[:3, :3] = R
    out[3:, 3:] = R
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    out[:3, 3:] = tx @ R
    return out


# --------------------------------------------------------------------------- wrist


def dh_transform(theta, d, a, alpha) -> np.ndarray:
    """Standard Denavit-Hartenberg link transform i-1_T_i = Rz(theta) Tz(d) Tx(a) Rx(alpha).

    theta, alpha in rad, d, a in m; all broadcast together -> (..., 4, 4).
    """
    theta, d, a, alpha = np.broadcast_arrays(
        *(_as_finite(n, v, (), batch=True) for n, v in
          (("theta", theta), ("d", d), ("a", a), ("alpha", alpha)))
    )
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    T = np.zeros(theta.shape + (4, 4))
    T[..., 0, 0] = ct
    T[..., 0, 1] = -st * ca
    T[..., 0, 2] = st * sa
    T[..., 0, 3] = a * ct
    T[..., 1, 0] = st
    T[..., 1, 1] = ct * ca
    T[..., 1, 2] = -ct * sa
    T[..., 1, 3] = a * st
    T[..., 2, 1] = sa
    T[..., 2, 2] = ca
    T[..., 2, 3] = d
    T[..., 3, 3] = 1.0
    return T


def _fill_rotation(q: np.ndarray, R: np.ndarray) -> None:
    # Closed form of 0Re = Rz(q1) Ry(q2) Rz(q3) (thesis eq. 4.2), written into R (..., 3, 3).
    c1, c2, c3 = np.cos(q[..., 0]), np.cos(q[..., 1]), np.cos(q[..., 2])
    s1, s2, s3 = np.sin(q[..., 0]), np.sin(q[..., 1]), np.sin(q[..., 2])
    R[..., 0, 0] = c1 * c2 * c3 - s1 * s3
    R[..., 0, 1] = -c1 * c2 * s3 - s1 * c3
    R[..., 0, 2] = c1 * s2
    R[..., 1, 0] = s1 * c2 * c3 + c1 * s3
    R[..., 1, 1] = -s1 * c2 * s3 + c1 * c3
    R[..., 1, 2] = s1 * s2
    R[..., 2, 0] = -s2 * c3
    R[..., 2, 1] = s2 * s3
    R[..., 2, 2] = c2


def base_to_ee_rotation(q, out: np.ndarray | None = None) -> np.ndarray:
    """Rotation 0Re(q) (columns = e axes in the base frame), closed form.

    q: (..., 3) joint angles in rad -> (..., 3, 3). Optional preallocated ``out``.
    """
    q = _as_finite("q", q, (3,), batch=True)
    if out is None:
        out = np.empty(q.shape[:-1] + (3, 3))
    else:
        _check_out("out", out, q.shape[:-1] + (3, 3))
    _fill_rotation(q, out)
    return out


def forward_kinematics(q, L: float) -> np.ndarray:
    """Pose 0Te (..., 4, 4) of the end-effector frame in the base frame.

    Closed form of the DH product 0T1 1T2 2Te (thesis eq. 4.2; tests check it against the
    product of :func:`dh_transform` with the DH table). q: (..., 3) rad; L: wrist offset in
    m. The origin sits at L * z_e from the wrist centre, which is the base origin.
    """
    q = _as_finite("q", q, (3,), batch=True)
    L = _finite_scalar("L", L)
    T = np.zeros(q.shape[:-1] + (4, 4))
    _fill_rotation(q, T[..., :3, :3])
    T[..., :3, 3] = L * T[..., :3, 2]
    T[..., 3, 3] = 1.0
    return T


def optical_axis(q) -> np.ndarray:
    """End-effector z axis in the base frame, z_e = (c1 s2, s1 s2, c2). q: (..., 3) rad."""
    q = _as_finite("q", q, (3,), batch=True)
    s2 = np.sin(q[..., 1])
    return np.stack((np.cos(q[..., 0]) * s2, np.sin(q[..., 0]) * s2, np.cos(q[..., 1])), axis=-1)


def ee_jacobian(q, L: float, out: np.ndarray | None = None) -> np.ndarray:
    """Geometric Jacobian eJe(q) (..., 6, 3) expressed in the end-effector frame.

    Maps joint rates q_dot (rad/s) to the end-effector velocity screw (v_e [m/s], w_e
    [rad/s]) expressed in e (thesis eq. 4.6)::

        [[ s2 s3 L,  c3 L, 0],
         [ c3 s2 L, -s3 L, 0],
         [ 0,        0,    0],
         [-c3 s2,    s3,   0],
         [ s2 s3,    c3,   0],
         [ c2,       0,    1]]

    It does not depend on q1. q: (..., 3) rad; L: wrist offset (m). ``out`` is an optional
    preallocated (..., 6, 3) float64 buffer, so the per-frame call allocates nothing large.
    """
    q = _as_finite("q", q, (3,), batch=True)
    L = _finite_scalar("L", L)
    if out is None:
        out = np.empty(q.shape[:-1] + (6, 3))
    else:
        _check_out("out", out, q.shape[:-1] + (6, 3))
    return _ee_jacobian_into(q, L, out)


def _ee_jacobian_into(q: np.ndarray, L: float, out: np.ndarray) -> np.ndarray:
    """ee_jacobian without input checks, for a hot loop whose inputs are already valid."""
    c2, s2 = np.cos(q[..., 1]), np.sin(q[..., 1])
    c3, s3 = np.cos(q[..., 2]), np.sin(q[..., 2])
    out[..., 0, 0] = s2 * s3 * L
    out[..., 0, 1] = c3 * L
    out[..., 1, 0] = c3 * s2 * L
    out[..., 1, 1] = -s3 * L
    out[..., 2, :2] = 0.0
    out[..., 3, 0] = -c3 * s2
    out[..., 3, 1] = s3
    out[..., 4, 0] = s2 * s3
    out[..., 4, 1] = c3
    out[..., 5, 0] = c2
    out[..., 5, 1] = 0.0
    out[..., :5, 2] = 0.0
    out[..., 5, 2] = 1.0
    return out


def ee_jacobian_rows(q1: float, q2: float, q3: float, L: float) -> list:
    """eJe (6, 3) for one configuration given as floats, as nested lists of floats (written
    straight into a caller's buffer by the control loop; q1 does not enter: eJe is in the
    end-effector frame)."""
    c2, s2 = math.cos(q2), math.sin(q2)
    c3, s3 = math.cos(q3), math.sin(q3)
    return [[s2 * s3 * L, c3 * L, 0.0],
            [c3 * s2 * L, -s3 * L, 0.0],
            [0.0, 0.0, 0.0],
            [-c3 * s2, s3, 0.0],
            [s2 * s3, c3, 0.0],
            [c2, 0.0, 1.0]]


def rotation_singularity_measure(q) -> np.ndarray | float:
    """det of the rotational block of eJe: -sin(q2). Zero at gimbal lock (axes 1 and 3
    aligned, q2 = 0 or pi); magnitude 1 at the home pose. q: (..., 3) rad."""
    q = _as_finite("q", q, (3,), batch=True)
    m = -np.sin(q[..., 1])
    return float(m) if np.ndim(m) == 0 else m
