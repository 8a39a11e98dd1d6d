"""Image-based visual servoing (IBVS) law in joint space for the 3-joint wrist.

Pure functions on numpy arrays: no I/O, no global state.

Conventions
-----------
- Features are point features in normalized image coordinates (``xy_norm``: x = X/Z,
  y = Y/Z in the camera frame c, dimensionless), shape (N, 2), or stacked as a (2N,)
  vector ``(x0, y0, x1, y1, ...)``.
- The task error is ``e = s - s*`` (current minus desired), stacked the same way.
- Camera velocity screws are ``(vx, vy, vz, wx, wy, wz)`` in the camera frame, m/s and
  rad/s; joint rates are rad/s.
- Control law (docs/control.md): ``q_dot = -lambda * (L_hat cVe eJe(q))^+ e``, where L_hat
  is the (2N, 6) interaction matrix, cVe the (6, 6) velocity twist from the end-effector
  to the camera frame, eJe the (6, 3) wrist Jacobian in the end-effector frame, and ^+ a
  damped (singularity-robust) pseudo-inverse.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .kinematics import (
    Q_HOME_RAD,
    _as_finite,
    _check_out,
    _finite_scalar,
    _rotation_angle_unchecked,
    ee_jacobian,
    forward_kinematics,
    invert_homogeneous,
    velocity_twist,
)

__all__ = [
    "INTERACTION_CHOICES",
    "interaction_matrix",
    "interaction_for",
    "feature_jacobian",
    "damped_pinv",
    "AdaptiveGain",
    "JointRates",
    "joint_rates",
    "integrate_setpoint",
    "KinematicLoopResult",
    "simulate_kinematic_loop",
]

#: Where the interaction matrix is evaluated (as ViSP's vpServo CURRENT / DESIRED / MEAN).
INTERACTION_CHOICES = ("current", "desired", "mean")

# damped_pinv uses the normal equations only while mu^2 >= this * |J|_F^2, i.e. while the
# damped normal matrix has condition number <~ 1e10 (>= 6 significant digits kept).
_MIN_RELATIVE_DAMPING_SQ = 1e-10


# --------------------------------------------------------------------------- features


def _as_points(name: str, s) -> np.ndarray:
    """Accept features as (N, 2) or stacked (2N,); return (N, 2)."""
    arr = np.asarray(s, dtype=np.float64)
    if arr.ndim == 1 and arr.size % 2 == 0 and arr.size > 0:
        arr = arr.reshape(-1, 2)
    return _as_finite(name, arr, (None, 2))


def _depths(name: str, depth_m, n: int) -> np.ndarray:
    z = np.asarray(depth_m, dtype=np.float64)
    if z.ndim == 0:
        z = np.full(n, float(z))
    z = _as_finite(name, z, (n,))
    if np.any(z <= 0.0):
        raise ValueError(f"{name} must be > 0 m (points in front of the camera), got min {z.min()}")
    return z


def interaction_matrix(xy_norm, depth_m, out: np.ndarray | None = None) -> np.ndarray:
    """Interaction matrix of N point features, (2N, 6).

    For point i at normalized (x, y) with depth Z (m, camera frame), rows 2i and 2i+1 are::

        [-1/Z,  0,   x/Z,  x y,    -(1 + x^2),  y]
        [ 0,   -1/Z, y/Z,  1 + y^2, -x y,      -x]

    so that ``s_dot = L @ v_c`` for the camera velocity screw v_c (camera frame). The three
    rotational columns do not depend on Z.

    xy_norm: (N, 2) or stacked (2N,); depth_m: scalar or (N,), > 0; out: optional
    preallocated (2N, 6) float64 buffer.
    """
    xy = _as_points("xy_norm", xy_norm)
    n = xy.shape[0]
    inv_z = 1.0 / _depths("depth_m", depth_m, n)
    if out is None:
        out = np.empty((2 * n, 6))
    else:
        _check_out("out", out, (2 * n, 6))
    return _interaction_into(xy, inv_z, out)


def _interaction_into(xy: np.ndarray, inv_z, out: np.ndarray) -> np.ndarray:
    """interaction_matrix without input checks (xy (N, 2), inv_z = 1/Z scalar or (N,))."""
    x = xy[:, 0]
    y = xy[:, 1]
    lx = out[0::2]
    ly = out[1::2]
    lx[:, 0] = -inv_z
    lx[:, 1] = 0.0
    lx[:, 2] = x * inv_z
    lx[:, 3] = x * y
    lx[:, 4] = -(1.0 + x * x)
    lx[:, 5] = y
    ly[:, 0] = 0.0
    ly[:, 1] = -inv_z
    ly[:, 2] = y * inv_z
    ly[:, 3] = 1.0 + y * y
    ly[:, 4] = -x * y
    ly[:, 5] = -x
    return out


def interaction_for(choice: str, s, s_star, depth_m, depth_star_m=None) -> np.ndarray:
    """Interaction matrix estimate L_hat (2N, 6) for the control law.

    choice: "current" -> L(s, Z); "desired" -> L(s*, Z*); "mean" -> 0.5 (L(s, Z) + L(s*, Z*))
    (ViSP's MEAN). s, s_star: (N, 2) or (2N,) normalized coordinates; depth_m: depth
    estimate(s) in m at the current pose; depth_star_m: at the desired pose (defaults to
    depth_m, the usual single configured depth estimate).
    """
    if choice not in INTERACTION_CHOICES:
        raise ValueError(f"choice must be one of {INTERACTION_CHOICES}, got {choice!r}")
    s = _as_points("s", s)
    s_star = _as_points("s_star", s_star)
    if s.shape != s_star.shape:
        raise ValueError(f"s_star must have the shape of s {s.shape}, got {s_star.shape}")
    if depth_star_m is None:
        depth_star_m = depth_m
    if choice == "current":
        return interaction_matrix(s, depth_m)
    if choice == "desired":
        return interaction_matrix(s_star, depth_star_m)
    L = interaction_matrix(s, depth_m)
    L += interaction_matrix(s_star, depth_star_m)
    L *= 0.5
    return L


def feature_jacobian(L_hat, cVe, eJe, out: np.ndarray | None = None) -> np.ndarray:
    """Feature Jacobian J = L_hat @ cVe @ eJe (2N, 3): s_dot = J q_dot (q_dot in rad/s).

    Evaluated as L_hat @ (cVe @ eJe) so the large factor is multiplied once (2N*6*3 flops).
    """
    L_hat = _as_finite("L_hat", L_hat, (None, 6))
    cVe = _as_finite("cVe", cVe, (6, 6))
    eJe = _as_finite("eJe", eJe, (6, 3))
    if out is None:
        return L_hat @ (cVe @ eJe)
    _check_out("out", out, (L_hat.shape[0], 3))
    return np.matmul(L_hat, cVe @ eJe, out=out)


def damped_pinv(J, damping: float) -> np.ndarray:
    """Damped (singularity-robust) pseudo-inverse J^+ = (J^T J + mu^2 I)^-1 J^T, (n, m).

    J: (m, n); damping mu >= 0 (units of J's singular values). In SVD terms each singular
    value sigma becomes sigma / (sigma^2 + mu^2), which is bounded by 1/(2 mu) and tends to
    0 (not infinity) as sigma -> 0; for sigma >> mu it is ~1/sigma. mu = 0 gives the
    Moore-Penrose pseudo-inverse.

    Method: the IBVS Jacobian is tall and thin (2N x 3), so the damped normal matrix
    J^T J + mu^2 I is 3x3 SPD; inverting it and multiplying by J^T costs O(2N * 9) flops
    versus an SVD of the 2N x 3 matrix. In CPython both are dominated by call overhead
    (measured on the dev machine for 18 to 400 rows: ~14-18 us here, ~13-19 us for the SVD
    form), so the choice is about flops on the A53 and growth with N, not about a measured
    win here. Squaring the condition number is harmless because the damping bounds it,
    cond <= (sigma_max^2 + mu^2) / mu^2; when that bound would exceed ~1e10
    (mu = 0 or mu^2 < 1e-10 |J|_F^2) the SVD form is used instead.
    A wide J uses J^T (J J^T + mu^2 I)^-1, so the inverted matrix is always the smaller one.
    """
    J = _as_finite("J", J, (None, None))
    mu = _finite_scalar("damping", damping)
    if mu < 0.0:
        raise ValueError(f"damping must be >= 0, got {mu}")
    return _damped_pinv(J, mu)


def _damped_pinv(J: np.ndarray, mu: float) -> np.ndarray:
    """damped_pinv without input checks."""
    m, n = J.shape
    mu2 = mu * mu
    if mu == 0.0:
        return np.linalg.pinv(J)
    if mu2 < _MIN_RELATIVE_DAMPING_SQ * float(np.sum(J * J)):
        U, sig, Vt = np.linalg.svd(J, full_matrices=False)
        return (Vt.T * (sig / (sig * sig + mu2))) @ U.T
    if n <= m:
        A = J.T @ J
        A.flat[:: n + 1] += mu2
        return np.linalg.inv(A) @ J.T
    A = J @ J.T
    A.flat[:: m + 1] += mu2
    return J.T @ np.linalg.inv(A)


@functools.lru_cache(maxsize=8)
def _monomial_map(inv_z: float) -> np.ndarray:
    """T (12, 6) with [Cx; Cy] = T M: the interaction rows of a point at depth 1/inv_z,
    written over its monomials b = (1, x, y, xy, x^2, y^2), are b Cx (x row) and b Cy (y row)
    times M (see :func:`damped_ls_step`). Read-only, cached per depth."""
    T = np.zeros((12, 6))
    # x row: [-1/Z, 0, x/Z, xy, -(1 + x^2), y]
    T[0, 0], T[0, 4] = -inv_z, -1.0      # 1
    T[1, 2] = inv_z                       # x
    T[2, 5] = 1.0                         # y
    T[3, 3] = 1.0                         # xy
    T[4, 4] = -1.0                        # x^2
    # y row: [0, -1/Z, y/Z, 1 + y^2, -xy, -x]
    T[6, 1], T[6, 3] = -inv_z, 1.0        # 1
    T[7, 5] = -1.0                        # x
    T[8, 2] = inv_z                       # y
    T[9, 4] = -1.0                        # xy
    T[11, 3] = 1.0                        # y^2
    T.flags.writeable = False
    return T


@functools.lru_cache(maxsize=8)
def _augmented_map(inv_z: float) -> np.ndarray:
    """T_aug (2, 8, 7): D_k = T_aug[k] @ [[M, 0], [0, 1]] (8, 4) is [[C_k, 0], [0, e_k]]
    with C_x, C_y the blocks of :func:`_monomial_map` and e_k picking the error column of
    that row kind, so that D_k^T H D_k holds C_k^T G C_k and C_k^T B^T e_k at once
    (:func:`damped_ls_step`). Read-only, cached per depth."""
    T = _monomial_map(inv_z)
    Ta = np.zeros((2, 8, 7))
    Ta[0, :6, :6], Ta[1, :6, :6] = T[:6], T[6:]
    Ta[0, 6, 6] = Ta[1, 7, 6] = 1.0
    Ta.flags.writeable = False
    return Ta


def _choice_map(choice: str) -> np.ndarray:
    """(8, 13): the workspace's rows [1 | x y x* y* | xx xy yx yy x*x* x*y* y*x* y*y*]
    (s = (x, y), s* = (x*, y*)) -> [1, b_x, b_y, b_xy, b_xx, b_yy, e_x, e_y]: the monomials of
    the interaction ``choice`` ("mean": their average over s and s*) and e = s - s*. Each
    output is one column, or the exact half of the sum of two (0.5 is a power of two), so
    the product forms them as the elementwise expressions would, bit for bit."""
    L = np.zeros((13, 8))
    L[0, 0] = 1.0
    cur = {1: 1, 2: 2, 6: 3, 5: 4, 8: 5}      # b index -> the workspace column (current)
    des = {3: 1, 4: 2, 10: 3, 9: 4, 12: 5}     # (desired)
    w = {"current": (1.0, 0.0), "desired": (0.0, 1.0), "mean": (0.5, 0.5)}[choice]
    for col, b in cur.items():
        L[col, b] += w[0]
    for col, b in des.items():
        L[col, b] += w[1]
    L[1, 6], L[3, 6] = 1.0, -1.0                # e_x = x - x*
    L[2, 7], L[4, 7] = 1.0, -1.0                # e_y = y - y*
    L = np.ascontiguousarray(L.T)
    L.flags.writeable = False
    return L


_CHOICE_MAPS = {c: _choice_map(c) for c in INTERACTION_CHOICES}


class LsWorkspace:
    """Scratch of :func:`damped_ls_step` for N points, reused across frames: the points and
    their pairwise products in one (13, N) buffer, row 0 the constant 1 (rows, not columns:
    numpy's loops run along the N points, not along 2-long inner axes), and the augmented
    [[M, 0], [0, 1]] (7, 4)."""

    def __init__(self, n: int):
        self.n = n
        self.Z = np.empty((13, n))
        self.Z[0] = 1.0
        self.pts = self.Z[1:5]                               # x y x* y*
        self.pairs = self.pts.reshape(2, 2, n)               # [[x, y], [x*, y*]]
        self.prods = self.Z[5:13].reshape(2, 2, 2, n)        # their outer products
        self.M = np.zeros((7, 4))
        self.M[6, 3] = 1.0


def ls_workspace(n: int) -> LsWorkspace:
    """Scratch for :func:`damped_ls_step` with N points."""
    return LsWorkspace(n)


def inv_spd_small(A: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive definite 2x2 or 3x3 matrix by cofactors.

    Why by hand: np.linalg.inv and solve spend 4-8 us a call on wrapping and type checks
    for 9 numbers; the callers' matrices are damped or well conditioned."""
    if A.shape == (2, 2):
        (a, b), (_, d) = A.tolist()
        det = a * d - b * b
        return np.array([[d, -b], [-b, a]]) / det
    (a, b, c), (_, d, e), (_, _, f) = A.tolist()
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    return np.array([[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]) / det


def damped_ls_step(s: np.ndarray, s_star: np.ndarray, choice: str, inv_z: float,
                    M: np.ndarray, mu: float, work: LsWorkspace | None = None) -> np.ndarray:
    """(L_hat M)^+ e, damped, without forming L_hat or J (no input checks), (3,).

    The per-frame product of the control laws: J^+ e for J = L_hat(choice) M, M = cVe eJe
    (6, 3), e = s - s* (N, 2), one depth estimate 1/Z = ``inv_z``, damping mu as
    :func:`damped_pinv`. Equal to ``_damped_pinv(L_hat @ M, mu) @ e`` up to round-off.

    Why by hand: each interaction row is linear in the six monomials b = (1, x, y, xy, x^2,
    y^2) of its point (the mean choice averages b over s and s*), so J's x rows are B Cx and
    its y rows B Cy, [Cx; Cy] = T M (:func:`_monomial_map`). With W = [B e_x e_y] (N, 8),
    H = W^T W holds G = B^T B and B^T e; J^T J = sum_k C_k^T G C_k and J^T e = sum_k
    C_k^T B^T e_k then come from D_k^T H D_k (:func:`_augmented_map`), and the damped 3x3
    system is solved by cofactors on floats. At these sizes the cost is the number of
    Python-level numpy calls, not flops: W is one product of the workspace's points and
    pairwise products with a constant map (:func:`_choice_map`), ~12 calls a frame in all.
    Filling L_hat column by column, multiplying it out and inverting took ~60 (58 us at
    N = 100 in a fast period of the dev VM); the previous form of this function, B row by
    row and J^T J, J^T e and the inverse as separate products, ~28 (20 us then). Measured
    interleaved with that previous form in one process: 60 -> 32 us at N = 100 (the VM
    loaded, ~2x slower than its fast period).
    ``work``: optional workspace from :func:`ls_workspace` (N), reused across frames.
    """
    n = s.shape[0]
    wk = work if work is not None and work.n == n else LsWorkspace(n)
    wk.M[:6, :3] = M
    return _ls_from_map(s, s_star, choice, inv_z, _augmented_map(inv_z), mu, wk, None)


def twist_map(inv_z: float, cVe: np.ndarray) -> np.ndarray:
    """(2, 8, 7): :func:`_augmented_map` times [[cVe, 0], [0, 1]], so that D_k = map[k] @
    [[eJe, 0], [0, 1]] (:func:`damped_ls_step_eje`): for a fixed mount the product cVe eJe
    need not be formed every frame. Read-only."""
    V = np.zeros((7, 7))
    V[:6, :6] = cVe
    V[6, 6] = 1.0
    out = _augmented_map(inv_z) @ V
    out.flags.writeable = False
    return out


def damped_ls_step_eje(s: np.ndarray, s_star: np.ndarray, choice: str, inv_z: float,
                       tmap: np.ndarray, cVe: np.ndarray, eJe_rows, mu: float,
                       work: LsWorkspace) -> np.ndarray:
    """:func:`damped_ls_step` for M = cVe eJe with ``tmap`` = :func:`twist_map` (inv_z,
    cVe) and eJe given as rows (6 lists of 3 floats, kinematics.ee_jacobian_rows), written
    into the workspace: the control core's per-frame form, two numpy calls fewer (the array
    of eJe and the product cVe eJe; cVe eJe is formed only on the undamped branch). Equal
    to damped_ls_step to round-off (the products associate differently); ``work`` must be
    for N points."""
    work.M[:6, :3] = eJe_rows
    return _ls_from_map(s, s_star, choice, inv_z, tmap, mu, work, cVe)


def _ls_from_map(s: np.ndarray, s_star: np.ndarray, choice: str, inv_z: float,
                 tmap: np.ndarray, mu: float, wk: LsWorkspace,
                 cVe: np.ndarray | None) -> np.ndarray:
    """The body of :func:`damped_ls_step`: wk.M holds [[M, 0], [0, 1]] (cVe None) or
    [[eJe, 0], [0, 1]] (tmap then includes cVe)."""
    n = s.shape[0]
    np.concatenate((s.T, s_star.T), out=wk.pts)
    np.multiply(wk.pairs[:, :, None], wk.pairs[:, None, :], out=wk.prods)
    W = _CHOICE_MAPS[choice] @ wk.Z                          # (8, N): [B e_x e_y]^T
    H = W @ W.T                                              # (8, 8)
    D = tmap @ wk.M                                          # (2, 8, 4)
    F = np.matmul(D.transpose(0, 2, 1), H @ D).tolist()      # (2, 4, 4)
    (a0, b0, c0, g0), (_, d0, e0, h0), (_, _, f0, i0), _ = F[0]
    (a1, b1, c1, g1), (_, d1, e1, h1), (_, _, f1, i1), _ = F[1]
    a, b, c, d, e, f = a0 + a1, b0 + b1, c0 + c1, d0 + d1, e0 + e1, f0 + f1   # J^T J
    g, h, i = g0 + g1, h0 + h1, i0 + i1                                         # J^T e
    mu2 = mu * mu
    if mu == 0.0 or mu2 < _MIN_RELATIVE_DAMPING_SQ * (a + d + f):
        # (nearly) undamped: the normal equations would lose digits; the SVD form instead
        M = wk.M[:6, :3].copy() if cVe is None else cVe @ wk.M[:6, :3]
        pts = s if choice == "current" else s_star
        L = _interaction_into(pts, inv_z, np.empty((2 * n, 6)))
        if choice == "mean":
            L += _interaction_into(s, inv_z, np.empty((2 * n, 6)))
            L *= 0.5
        return _damped_pinv(L @ M, mu) @ (s - s_star).reshape(-1)
    a += mu2
    d += mu2
    f += mu2
    # the damped 3x3 SPD system by cofactors (as inv_spd_small, on the upper triangle)
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    return np.array([(c00 * g + c01 * h + c02 * i) / det, (c01 * g + c11 * h + c12 * i) / det,
                     (c02 * g + c12 * h + c22 * i) / det])


# --------------------------------------------------------------------------- gain


@dataclass(frozen=True)
class AdaptiveGain:
    """Adaptive gain as ViSP's vpAdaptiveGain (1/s).

    lambda(x) = (lambda0 - lambda_inf) * exp(-slope * x / (lambda0 - lambda_inf)) + lambda_inf

    with x = ||e||_inf (see :meth:`for_error`). lambda(0) = lambda0, lambda(x -> inf) =
    lambda_inf and d lambda / dx at 0 = -slope: a high gain near convergence for a fast
    final approach and a low gain for large errors to avoid big jumps. When
    lambda0 == lambda_inf the gain is constant (ViSP likewise sets the exponent to 0);
    slope == 0 also gives a constant gain, lambda0 (as in ViSP). Defaults are ViSP's
    DEFAULT_LAMBDA_ZERO / _INFINITY / _SLOPE.

    Unlike ViSP, a gain that grows with the error (lambda0 < lambda_inf) or a negative slope
    (which would make the exponential diverge) is rejected.
    """

    lambda0: float = 1.666
    lambda_inf: float = 0.1666
    slope: float = 1.666

    def __post_init__(self) -> None:
        lam0 = _finite_scalar("lambda0", self.lambda0)
        lam_inf = _finite_scalar("lambda_inf", self.lambda_inf)
        slope = _finite_scalar("slope", self.slope)
        if lam_inf <= 0.0:
            raise ValueError(f"lambda_inf must be > 0 (1/s), got {lam_inf}")
        if lam0 < lam_inf:
            raise ValueError(f"lambda0 must be >= lambda_inf ({lam_inf}), got {lam0}")
        if slope < 0.0:
            raise ValueError(f"slope must be >= 0 (1/s per unit of ||e||inf), got {slope}")
        object.__setattr__(self, "lambda0", lam0)
        object.__setattr__(self, "lambda_inf", lam_inf)
        object.__setattr__(self, "slope", slope)

    @classmethod
    def constant(cls, gain: float) -> "AdaptiveGain":
        """A constant gain lambda (1/s), lambda > 0."""
        gain = _finite_scalar("gain", gain)
        if gain <= 0.0:
            raise ValueError(f"gain must be > 0 (1/s), got {gain}")
        return cls(gain, gain, 0.0)

    @property
    def is_constant(self) -> bool:
        return self.lambda0 == self.lambda_inf or self.slope == 0.0

    def value(self, x: float) -> float:
        """lambda(x) for a scalar x >= 0 (x = ||e||_inf in normalized coordinates)."""
        x = _finite_scalar("x", x)
        if x < 0.0:
            raise ValueError(f"x must be >= 0, got {x}")
        a = self.lambda0 - self.lambda_inf
        if a == 0.0:  # constant gain; avoids slope / 0
            return self.lambda_inf
        return a * math.exp(-self.slope * x / a) + self.lambda_inf

    __call__ = value

    def for_error(self, e) -> float:
        """lambda(||e||_inf) for an error vector e (as ViSP's operator()(vpColVector))."""
        e = _as_finite("e", e, (None,))
        return self._value(float(np.max(np.abs(e))) if e.size else 0.0)

    def _value(self, x: float) -> float:
        """value() without input checks (x finite, >= 0)."""
        a = self.lambda0 - self.lambda_inf
        if a == 0.0:
            return self.lambda_inf
        return a * math.exp(-self.slope * x / a) + self.lambda_inf


def _gain_value(gain, e: np.ndarray) -> float:
    if isinstance(gain, AdaptiveGain):
        return gain.for_error(e)
    lam = _finite_scalar("gain", gain)
    if lam <= 0.0:
        raise ValueError(f"gain must be > 0 (1/s), got {lam}")
    return lam


# --------------------------------------------------------------------------- law


@dataclass(frozen=True)
class JointRates:
    """Result of one evaluation of the control law.

    q_dot_rad_s: (3,) commanded joint rates (rad/s).
    feature_jacobian: (2N, 3) J = L_hat cVe eJe, s_dot ~ J q_dot (for feed-forward).
    feature_jacobian_pinv: (3, 2N) the damped pseudo-inverse of J used for q_dot.
    gain: the gain lambda (1/s) actually applied.
    """

    q_dot_rad_s: np.ndarray
    feature_jacobian: np.ndarray
    feature_jacobian_pinv: np.ndarray
    gain: float


def joint_rates(e, L_hat, cVe, eJe, gain, damping: float) -> JointRates:
    """Joint-space IBVS law q_dot = -lambda (L_hat cVe eJe)^+ e.

    e: (2N,) error s - s* (current minus desired), stacked (x0, y0, x1, y1, ...), normalized
    coordinates. L_hat: (2N, 6) interaction estimate (:func:`interaction_for`). cVe: (6, 6)
    end-effector -> camera twist (:func:`~gimbal_vbac.control.kinematics.velocity_twist`). eJe:
    (6, 3) wrist Jacobian at the current q. gain: lambda in 1/s (float > 0) or an
    :class:`AdaptiveGain`. damping: mu >= 0 of :func:`damped_pinv`.

    With an exact model and mu = 0 the error decays as e(t) = e(0) exp(-lambda t) (to first
    order); damping slows the direction of singular value sigma by sigma^2/(sigma^2 + mu^2).
    """
    e = _as_finite("e", e, (None,))
    L_hat = _as_finite("L_hat", L_hat, (None, 6))
    if L_hat.shape[0] != e.shape[0]:
        raise ValueError(f"L_hat must have shape ({e.shape[0]}, 6) to match e, got {L_hat.shape}")
    J = feature_jacobian(L_hat, cVe, eJe)
    J_pinv = damped_pinv(J, damping)
    lam = _gain_value(gain, e)
    q_dot = J_pinv @ e
    q_dot *= -lam
    return JointRates(q_dot, J, J_pinv, lam)


def integrate_setpoint(q_cmd_rad, q_dot_rad_s, dt_s: float, lower_rad, upper_rad,
                       max_speed_rad_s) -> tuple[np.ndarray, np.ndarray]:
    """Integrate joint rates into the next position setpoint, respecting servo limits.

    1. Speed: if any |q_dot_i| exceeds max_speed_i (rad/s), the whole vector is scaled by
       the smallest ratio max_speed_i / |q_dot_i|. Scaling (rather than clipping each joint)
       keeps the direction the control law asked for, so the image motion stays on its
       planned path, only slower.
    2. q_new = q_cmd + q_dot * dt_s (dt_s = frame period, s).
    3. Position: clip to [lower_rad, upper_rad].

    q_cmd_rad, lower_rad, upper_rad: (3,); q_dot_rad_s: (3,); max_speed_rad_s: scalar or
    (3,), > 0. Returns (q_new (3,), at_limit (3,) bool: joint sits at its lower or upper
    limit after clipping). Pure: inputs are not modified.
    """
    q = _as_finite("q_cmd_rad", q_cmd_rad, (3,))
    qd = _as_finite("q_dot_rad_s", q_dot_rad_s, (3,))
    dt = _finite_scalar("dt_s", dt_s)
    if dt <= 0.0:
        raise ValueError(f"dt_s must be > 0 s, got {dt}")
    lo = _as_finite("lower_rad", lower_rad, (3,))
    hi = _as_finite("upper_rad", upper_rad, (3,))
    if np.any(lo >= hi):
        raise ValueError(f"lower_rad must be < upper_rad per joint, got {lo} and {hi}")
    vmax = np.asarray(max_speed_rad_s, dtype=np.float64)
    if vmax.ndim == 0:
        vmax = np.full(3, vmax)
    vmax = _as_finite("max_speed_rad_s", vmax, (3,))
    if np.any(vmax <= 0.0):
        raise ValueError(f"max_speed_rad_s must be > 0 rad/s, got {vmax}")
    return integrate_setpoint_unchecked(q, qd, dt, lo, hi, vmax)


def integrate_setpoint_unchecked(q, qd, dt, lo, hi, vmax) -> tuple[np.ndarray, np.ndarray]:
    """integrate_setpoint without input checks (vmax: (3,))."""
    # (np.minimum/np.maximum, not np.clip: same result, a third of the call overhead)
    scale = float((np.abs(qd) / vmax).max())
    if scale > 1.0:
        qd = qd / scale
    q_new = np.minimum(np.maximum(q + qd * dt, lo), hi)
    at_limit = (q_new <= lo) | (q_new >= hi)
    return q_new, at_limit


def integrate_setpoint_floats(q: list, qd: list, dt: float, lo: list, hi: list,
                              vmax: list) -> tuple[list, list]:
    """integrate_setpoint_unchecked on lists of 3 floats (the feed-forward law's per-frame
    case): the same operations in the same order, so the same bits, without ~8 numpy calls
    on 3-vectors (1-3 us each)."""
    scale = max(abs(qd[0]) / vmax[0], abs(qd[1]) / vmax[1], abs(qd[2]) / vmax[2])
    if scale > 1.0:
        qd = [qd[0] / scale, qd[1] / scale, qd[2] / scale]
    q_new = [min(max(q[j] + qd[j] * dt, lo[j]), hi[j]) for j in range(3)]
    at_limit = [q_new[j] <= lo[j] or q_new[j] >= hi[j] for j in range(3)]
    return q_new, at_limit


# --------------------------------------------------------------------------- simulation


@dataclass(frozen=True)
class KinematicLoopResult:
    """Trace of :func:`simulate_kinematic_loop`, one row per frame k = 0..n_steps.

    t_s: (K,) time (s). q_rad: (K, 3) joint angles. q_dot_rad_s: (K, 3) commanded rates at
    frame k (the last row is the rate that would be applied next). feature_error: (K,)
    ||s - s*||_2 (normalized coordinates). rotation_error_deg: (K,) rotation angle of
    0Re(q) 0Re(q_home)^T (deg), the pointing error with respect to the home attitude.
    """

    t_s: np.ndarray
    q_rad: np.ndarray
    q_dot_rad_s: np.ndarray
    feature_error: np.ndarray
    rotation_error_deg: np.ndarray


def target_grid(depth_m: float, spread_rad: float, grid: int) -> np.ndarray:
    # Points on the plane Z = depth_m of the home camera frame, on a grid x angles x y angles
    # in [-spread, spread]: normalized coordinates tan(angle). Returns (grid^2, 3) in m.
    ang = np.linspace(-spread_rad, spread_rad, grid)
    xs, ys = np.meshgrid(np.tan(ang), np.tan(ang), indexing="xy")
    return depth_m * np.stack((xs.ravel(), ys.ravel(), np.ones(xs.size)), axis=-1)


def project_to_camera(cM0: np.ndarray, P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # Points P0 (N, 3) in the base frame -> normalized coords (N, 2) and depths (N,) in c.
    Pc = P0 @ cM0[:3, :3].T + cM0[:3, 3]
    z = Pc[:, 2]
    if np.any(z <= 0.0):
        raise RuntimeError("a target point went behind the camera; offset too large")
    return Pc[:, :2] / z[:, None], z


def simulate_kinematic_loop(
    q_offset_rad,
    *,
    n_steps: int = 400,
    dt_s: float = 1.0 / 45.0,
    gain=1.0,
    damping: float = 0.01,
    wrist_offset_m: float = 0.03,
    cMe=None,
    depth_m: float = 1.0,
    depth_estimate_m: float | None = None,
    spread_rad: float = 0.3,
    grid: int = 3,
    interaction: str = "current",
    q_home_rad=Q_HOME_RAD,
) -> KinematicLoopResult:
    """Closed-loop IBVS on the wrist kinematics with perfect actuation (no servo model).

    A grid x grid set of points lies on the plane at depth_m (m) in front of the camera at
    the home pose q_home_rad, spread +-spread_rad in the view; the points are fixed in the
    base frame. The desired features s* are their projections at q_home. The wrist starts
    at q_home + q_offset_rad; at each frame the features are projected through the camera
    at the current q (camera pose 0Mc = 0Te(q, L) eMc, so the wrist offset L translates the
    camera as it turns), the law computes q_dot with L_hat from ``interaction`` and the
    depth estimate ``depth_estimate_m`` (defaults to the true depth_m), and q += q_dot dt_s.

    gain: 1/s, float or :class:`AdaptiveGain`; damping: mu of :func:`damped_pinv`;
    cMe: (4, 4) camera mounting transform (identity by default). Raises RuntimeError if a
    target point goes behind the camera (offsets far beyond the +-spread_rad field).
    """
    q_off, q_home, n_steps, dt, L, depth, z_hat = _kinematic_loop_args(
        q_offset_rad, q_home_rad, n_steps, dt_s, wrist_offset_m, depth_m, depth_estimate_m,
        grid, interaction)
    cMe = np.eye(4) if cMe is None else _as_finite("cMe", cMe, (4, 4))
    eMc = invert_homogeneous(cMe)
    cVe = velocity_twist(cMe)
    P0, s_star, R_home_T = _home_scene(q_home, L, eMc, depth,
                                       _finite_scalar("spread_rad", spread_rad), int(grid))
    K = n_steps + 1
    t = np.arange(K) * dt
    q_hist = np.empty((K, 3))
    qd_hist = np.empty((K, 3))
    err = np.empty(K)
    rot_err_deg = np.empty(K)
    eJe = np.empty((6, 3))  # reused buffer: the loop body allocates only small arrays
    q = q_home + q_off
    for k in range(K):
        T0e = forward_kinematics(q, L)
        s, _ = project_to_camera(invert_homogeneous(T0e @ eMc), P0)
        e = (s - s_star).ravel()
        L_hat = interaction_for(interaction, s, s_star, z_hat)
        res = joint_rates(e, L_hat, cVe, ee_jacobian(q, L, out=eJe), gain, damping)
        q_hist[k] = q
        qd_hist[k] = res.q_dot_rad_s
        err[k] = np.linalg.norm(e)
        rot_err_deg[k] = math.degrees(_rotation_angle_unchecked(T0e[:3, :3] @ R_home_T))
        q = q + res.q_dot_rad_s * dt
    return KinematicLoopResult(t, q_hist, qd_hist, err, rot_err_deg)


def _kinematic_loop_args(q_offset_rad, q_home_rad, n_steps, dt_s, wrist_offset_m, depth_m,
                         depth_estimate_m, grid, interaction):
    """The checked arguments of :func:`simulate_kinematic_loop` (ValueError naming the first
    bad one): (q_off, q_home, n_steps, dt_s, L_m, depth_m, depth_estimate_m)."""
    q_off = _as_finite("q_offset_rad", q_offset_rad, (3,))
    q_home = _as_finite("q_home_rad", q_home_rad, (3,))
    if int(n_steps) != n_steps or n_steps < 0:
        raise ValueError(f"n_steps must be a non-negative integer, got {n_steps!r}")
    dt = _finite_scalar("dt_s", dt_s)
    if dt <= 0.0:
        raise ValueError(f"dt_s must be > 0 s, got {dt}")
    L = _finite_scalar("wrist_offset_m", wrist_offset_m)
    depth = _finite_scalar("depth_m", depth_m)
    if depth <= 0.0:
        raise ValueError(f"depth_m must be > 0 m, got {depth}")
    z_hat = depth if depth_estimate_m is None else _finite_scalar("depth_estimate_m", depth_estimate_m)
    if z_hat <= 0.0:
        raise ValueError(f"depth_estimate_m must be > 0 m, got {z_hat}")
    if int(grid) != grid or grid < 2:
        raise ValueError(f"grid must be an integer >= 2, got {grid!r}")
    if interaction not in INTERACTION_CHOICES:
        raise ValueError(f"interaction must be one of {INTERACTION_CHOICES}, got {interaction!r}")
    return q_off, q_home, int(n_steps), dt, L, depth, z_hat


def _home_scene(q_home: np.ndarray, L: float, eMc: np.ndarray, depth: float, spread_rad: float,
                grid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The target of :func:`simulate_kinematic_loop`: its points in the base frame P0 (N, 3),
    fixed from then on; their projections s* (N, 2) at home; 0Re(q_home)^T."""
    # Scene: points in the home camera frame -> base frame (fixed from then on).
    P_home_c = target_grid(depth, spread_rad, grid)
    Mc_home = forward_kinematics(q_home, L) @ eMc  # 0Mc at home
    P0 = P_home_c @ Mc_home[:3, :3].T + Mc_home[:3, 3]
    s_star, _ = project_to_camera(invert_homogeneous(Mc_home), P0)
    R_home_T = forward_kinematics(q_home, L)[:3, :3].T  # 0Re(q_home)^T
    return P0, s_star, R_home_T
