"""Pan-follow: per axis, hold the view or follow the hand's slow motion (docs/modes.md).

On a hand-held gimbal the usual setting is "hold-hold-pan": pitch and roll hold the locked
view, yaw follows the hand slowly (STorM32's pan mode, SimpleBGC's follow mode). Here each
axis of ``control.follow`` (yaw = joint q1, pitch = q2, roll = q3) is ``hold`` or
``follow``.

How a followed axis follows: the hold law keeps the features on their desired positions s*,
so the joints take up the hand's motion, and a joint's offset from its centre (the joint
angle when following began: the lock, or the end of a commanded attitude move) is how far
the hand has turned away from the view. Past a deadband the reference view is moved back
toward the centre at the rate

    phi_dot_i = -dz(q_i - q_centre_i) / tau,     dz(e) = sign(e) max(|e| - deadband, 0),

a first-order follower of time constant tau (``control.follow.time_constant_s``). dz is
continuous (a soft deadband): at the deadband's edge the follow rate starts from zero, so
the setpoint never steps there. A constant hand rate w is followed with a lag of
deadband + w tau in angle, tau (+ deadband / w) in time.

The reference view moves by rotating the desired features, not by re-referencing the
tracker (a relock would drop the features' histories and count as a new reference every
frame). The followed angles phi (joint space, integrated from phi_dot) turn the desired
camera frame as the joints would turn the camera with the base where it was when following
began: c_ref R c_d = 0Rc(q_c)^T 0Rc(q_c + phi). So a followed yaw turns the view about the
yaw axis of the base at the lock -- the vertical, when the hand was level then -- and the
held axes stay held in the world even while the hand tilts (turning about the base's
current yaw axis instead tilted the view with the hand: pitch and roll 0.66 / 0.54 deg RMS
instead of 0.18 / 0.13 on the handheld profile). Every desired feature x* (normalized, in the
reference view) is taken to s*_f = pi(c_ref R c_d^T x*). The feature lock keeps the fast part
of the hand's motion out of the image as in ``hold``; only the slow, followed part moves it.

Pure: arrays in, arrays out. Angles rad, rates rad/s, times s.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from ..config import Config
from ..control.kinematics import base_to_ee_rotation, homogeneous, rpy_deg_to_matrix
from ..vocabulary import FOLLOW_AXES

__all__ = ["FollowController", "soft_deadband", "AXES", "follow_report", "world_angles_deg"]

#: The axes of control.follow, in joint order.
AXES = ("yaw", "pitch", "roll")


def soft_deadband(e: np.ndarray, deadband: float) -> np.ndarray:
    """sign(e) max(|e| - deadband, 0): zero inside, continuous at the edge."""
    e = np.asarray(e, float)
    return np.sign(e) * np.maximum(np.abs(e) - deadband, 0.0)


class FollowController:
    """Moves the hold law's desired features with the followed axes (module docstring).

    ``axes``: per joint True (follow) / False (hold), from ``control.follow``;
    :meth:`set_axes` changes them. :meth:`reset` at a new centre (lock, end of an attitude
    move); :meth:`reference_changed` when the tracker takes a new reference.
    """

    def __init__(self, cfg: Config):
        f = cfg.control.follow
        self.deadband_rad = math.radians(f.deadband_deg)
        self.time_constant_s = float(f.time_constant_s)
        self.axes = np.array([getattr(f, a) == "follow" for a in AXES])
        mount = cfg.kinematics.camera_mount
        self._cRe = homogeneous(rpy_deg_to_matrix(*mount.rpy_deg), np.zeros(3))[:3, :3]
        self.q_centre: Optional[np.ndarray] = None
        self.phi_rad = np.zeros(3)          # joint angle followed since the centre, per axis
        self.phi_dot_rad_s = np.zeros(3)    # this frame's follow rate per joint
        self.offset_rad = np.zeros(3)       # this frame's joint offset from the centre
        self._phi_ref = np.zeros(3)         # phi when the tracker's reference was taken
        self._R_c_ref: Optional[np.ndarray] = None   # 0Rc(q_c + phi_ref)^T
        self._ref_count: Optional[tuple[int, int]] = None

    # ------------------------------------------------------------------ state

    def set_axes(self, settings: dict) -> None:
        """{'yaw': 'follow', ...}: the axes named change, the others stay."""
        for name, value in settings.items():
            if value not in FOLLOW_AXES:
                raise ValueError(f"{name}: expected one of {', '.join(FOLLOW_AXES)}, got {value!r}")
            self.axes[AXES.index(name)] = value == "follow"

    @property
    def following(self) -> bool:
        return bool(self.axes.any())

    def describe(self) -> str:
        """'yaw follow, pitch hold, roll hold'."""
        return ", ".join(f"{a} {'follow' if on else 'hold'}" for a, on in zip(AXES, self.axes))

    def _R0c(self, q: np.ndarray) -> np.ndarray:
        return base_to_ee_rotation(q) @ self._cRe.T

    def reset(self, q_centre_rad) -> None:
        """Follow from here: the joints' centre is q_centre_rad, the desired view the
        tracker's reference."""
        self.q_centre = np.array(q_centre_rad, float)
        self.phi_rad = np.zeros(3)
        self.reference_changed()

    def reference_changed(self) -> None:
        """The tracker took a new reference (at the view where the camera is, the desired
        one): the desired features are its own again, the follow goes on from there."""
        self._phi_ref = self.phi_rad.copy()
        self._R_c_ref = None
        self.phi_dot_rad_s = np.zeros(3)

    # ------------------------------------------------------------------ per frame

    def desired(self, xy_desired_norm: np.ndarray, q_cmd_rad: np.ndarray, dt_s: float,
                ref_count: Optional[tuple[int, int]] = None) -> np.ndarray:
        """The desired features (N, 2) of this frame, after moving the desired view by the
        followed axes for dt_s. q_cmd_rad: the joints' setpoint (the hold law's answer to the
        hand); ref_count: the tracker's (locks, relocks), to notice a new reference."""
        q = np.asarray(q_cmd_rad, float)
        if self.q_centre is None:
            self.reset(q)
        if ref_count is not None and ref_count != self._ref_count:
            if self._ref_count is not None:
                self.reference_changed()
            self._ref_count = ref_count
        self.offset_rad = q - self.q_centre
        rate = -soft_deadband(self.offset_rad, self.deadband_rad) / self.time_constant_s
        rate = np.where(self.axes, rate, 0.0)
        self.phi_dot_rad_s = rate
        self.phi_rad = self.phi_rad + rate * dt_s
        if not np.any(self.phi_rad != self._phi_ref):
            return np.asarray(xy_desired_norm, float)
        if self._R_c_ref is None:
            self._R_c_ref = self._R0c(self.q_centre + self._phi_ref).T
        R_ref_d = self._R_c_ref @ self._R0c(self.q_centre + self.phi_rad)
        x = np.asarray(xy_desired_norm, float)
        X = np.empty((x.shape[0], 3))
        X[:, :2] = x
        X[:, 2] = 1.0
        Xd = X @ R_ref_d                   # rows: (c_ref R c_d^T x)^T
        return Xd[:, :2] / Xd[:, 2:3]


# ---------------------------------------------------------------------- the sim report


def world_angles_deg(R_wc: np.ndarray) -> np.ndarray:
    """(K, 3) yaw, pitch, roll (deg) of camera orientations R_wc (K, 3, 3) in a z-up world:
    the azimuth and elevation of the optical axis (camera z) and the roll of the image about
    it (camera x against the horizon); unwrapped in time."""
    R = np.asarray(R_wc, float).reshape(-1, 3, 3)
    yaw = np.unwrap(np.arctan2(R[:, 1, 2], R[:, 0, 2]))
    pitch = np.arcsin(np.clip(R[:, 2, 2], -1.0, 1.0))
    roll = np.unwrap(np.arctan2(R[:, 2, 0], -R[:, 2, 1]))
    return np.degrees(np.stack([yaw, pitch, roll], axis=1))


def _delay_s(hand: np.ndarray, cam: np.ndarray, dt: float, max_lag_s: float) -> Optional[float]:
    """The delay (s) of ``cam`` behind ``hand`` maximising their cross-correlation (both
    mean-removed), refined between frames by a parabola through the peak."""
    a, b = hand - hand.mean(), cam - cam.mean()
    n = a.size
    kmax = min(int(max_lag_s / dt), n // 2)
    if kmax < 2 or not np.any(a) or not np.any(b):
        return None
    c = np.array([np.dot(a[:n - k], b[k:]) / (n - k) for k in range(kmax + 1)])
    k = int(np.argmax(c))
    if 0 < k < kmax:
        den = c[k - 1] - 2 * c[k] + c[k + 1]
        frac = 0.5 * (c[k - 1] - c[k + 1]) / den if den != 0 else 0.0
        return float((k + frac) * dt)
    return float(k * dt)


# The true camera angles are smoothed over this long (s) before they are differentiated:
# the servos move in 0.05 deg ticks and the hold law corrects every frame, and neither is
# the follow's motion.
SMOOTHING_S = 0.2


def _smooth(x: np.ndarray, dt: float) -> np.ndarray:
    n = max(1, int(round(SMOOTHING_S / dt)))
    return np.convolve(x, np.ones(n) / n, mode="valid") if x.size >= n else x[:0]


def _time_constant_s(hand: np.ndarray, cam: np.ndarray, dt: float) -> Optional[float]:
    """The first-order lag tau that best explains the camera's motion behind the hand,
    least squares of tau y' + c = x - y (x hand, y camera; c absorbs the deadband's mean
    offset). For a steady pan it is the delay of the camera behind the hand."""
    x, y = _smooth(hand, dt), _smooth(cam, dt)
    if y.size < 5:
        return None
    yd = np.gradient(y, dt)
    A = np.stack([yd, np.ones_like(yd)], axis=1)
    sol, *_ = np.linalg.lstsq(A, x - y, rcond=None)
    return float(sol[0])


def _rms_jerk(angle_deg: np.ndarray, dt: float) -> Optional[float]:
    if angle_deg.size < 8:
        return None
    jerk = np.diff(angle_deg, 3) / dt ** 3
    return float(np.sqrt(np.mean(jerk * jerk)))


def follow_report(t_s, R_hand, R_cam, follow_axes, *, phi_deg=None, offset_deg=None,
                  deadband_deg: float = 0.0, settle_s: float = 1.0,
                  max_lag_s: float = 3.0) -> dict:
    """Report fields of the follow (and hold) mode from ground truth and the follow law.

    t_s (K,) exposure times from the first lock on (uniform frame spacing); R_hand (K, 3, 3):
    the camera orientation the hand alone would give (the gimbal at its home pose); R_cam:
    the true camera orientation; follow_axes: (3,) bool, yaw/pitch/roll followed; phi_deg,
    offset_deg (K, 3): the follow law's followed angle and joint offset from the centre per
    frame (FollowController.phi_rad, offset_rad); deadband_deg: its deadband. Samples from
    ``settle_s`` after the first on. Per axis:

    - ``held_rms_deg`` (held axes): RMS of the camera's world angle (world_angles_deg) about
      its value at the first sample (the lock);
    - ``follow_lag_s`` (followed): the first-order time constant by which the camera's world
      angle follows the hand's (_time_constant_s); ``follow_delay_s``: the cross-correlation
      delay (shorter on a hand-held motion: a first-order lag delays a frequency f by
      tau / (1 + (2 pi f tau)^2) only);
    - ``follow_jerk``: RMS jerk (deg/s^3) of the followed angle phi (what the follow asks the
      hold law for; the true camera adds the hold law's usual error), ``hand_jerk`` that of
      the hand's world angle;
    - ``follow_edge_step_deg``: the largest change of phi in one frame while the joint
      offset is within 0.5 deg of the deadband's edge (compare: one firmware tick).
    """
    t = np.asarray(t_s, float)
    out: dict = {"held_rms_deg": {}, "follow_lag_s": {}, "follow_delay_s": {},
                 "follow_jerk": {}, "hand_jerk": {}, "follow_edge_step_deg": {}}
    if t.size < 10:
        return out
    sel = t >= t[0] + settle_s
    t = t[sel]
    cam_all = world_angles_deg(R_cam)
    ref = cam_all[0]                       # the view at the first lock
    cam = cam_all[sel]
    hand = world_angles_deg(R_hand)[sel]
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    if t.size < 10 or not dt > 0:
        return out
    phi = np.asarray(phi_deg, float)[sel] if phi_deg is not None else None
    off = np.asarray(offset_deg, float)[sel] if offset_deg is not None else None
    for i, name in enumerate(AXES):
        if not follow_axes[i]:
            e = cam[:, i] - ref[i]
            out["held_rms_deg"][name] = float(np.sqrt(np.mean(e * e)))
            continue
        out["follow_lag_s"][name] = _time_constant_s(hand[:, i], cam[:, i], dt)
        out["follow_delay_s"][name] = _delay_s(hand[:, i], cam[:, i], dt, max_lag_s)
        out["hand_jerk"][name] = _rms_jerk(hand[:, i], dt)
        if phi is not None:
            out["follow_jerk"][name] = _rms_jerk(phi[:, i], dt)
        if phi is not None and off is not None:
            near = np.abs(np.abs(off[1:, i]) - deadband_deg) < 0.5
            steps = np.abs(np.diff(phi[:, i]))[near]
            out["follow_edge_step_deg"][name] = float(steps.max()) if steps.size else None
    return out
