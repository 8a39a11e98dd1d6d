"""Camera attitude relative to the base, and planned moves to a commanded attitude.

The MAVLink gimbal protocol (docs/mavlink.md) speaks of the camera's attitude relative to the
vehicle, here the gimbal base: the rotation from the base's forward-right-down frame b to the
gimbal frame g (x along the optical axis, y to the image's right, z to the image's bottom),
as a quaternion (w, x, y, z) or as yaw-pitch-roll angles, intrinsic z-y'-x'' (yaw positive to
the right, pitch positive up, roll positive to the right). At the home pose it is the
identity.

Our frames (docs/control.md): the base frame 0 is x forward, y left, z up; the camera frame c
is OpenCV's (x right, y down, z forward), fixed to the end effector by cMe. So

    bRg = F 0Rc(q) P,   F = diag(1, -1, -1) (FLU -> FRD),   P = [x_g y_g z_g] in c.

:func:`joints_for_attitude` inverts the wrist: 0Re = Rz(q1) Ry(q2) Rz(q3) is a z-y-z Euler
decomposition, unique with q2 in (0, 180 deg) -- the pitch joint's range never contains 0 or
180 (the config loader refuses it), so every attitude has at most one joint solution, and
one outside the joint limits is refused, never clamped.

:class:`AttitudeMove` is the planned move to such an attitude: the geodesic of the slew
mode (:class:`~gimbal_vbac.modes.slew.GeodesicPlan`, quintic time-scaling, the same rate
and acceleration limits ``modes.slew.*``) between the attitude at the start and the goal,
turned into joint setpoints through :func:`joints_for_attitude` at every frame, open loop in
joint space: the commanded attitude is relative to the base, which is what the joints set.
The view reached is then held by the hold (or follow) law. With rates instead of an attitude
it moves the attitude target at those yaw/pitch/roll rates, stopping each axis at its joint
limit.

Pure: numpy on arrays, no I/O. Angles rad, rates rad/s, times s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..config import Config
from ..control.kinematics import base_to_ee_rotation, homogeneous, rotation_angle, rpy_deg_to_matrix
from ..control.output import ControlOutput, make_output
from ..control.wrist import Wrist, hold_output
from .slew import GeodesicPlan, plan_geodesic

__all__ = ["AttitudeError", "AttitudeKinematics", "AttitudeMove", "attitude_error_deg", "euler_to_matrix",
           "matrix_to_euler", "matrix_to_quaternion", "quaternion_to_matrix", "PHASES"]

#: AttitudeMove.phase values.
PHASES = ("idle", "move", "rate", "done")

# FLU base axes -> FRD, and the gimbal frame's axes in camera coordinates.
_F = np.diag([1.0, -1.0, -1.0])
_P = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
# Joint limits are checked with this tolerance (rad): an attitude computed from joints at a
# limit must come back inside.
_LIMIT_TOL_RAD = 1e-9
# Step of the finite difference that gives the joint rate of the planned path (s).
_RATE_STEP_S = 0.005


class AttitudeError(ValueError):
    """An attitude the wrist cannot take (outside the joint limits, or not a rotation)."""


def euler_to_matrix(yaw_rad: float, pitch_rad: float, roll_rad: float) -> np.ndarray:
    """bRg of intrinsic z-y'-x'' angles (rad): Rz(yaw) Ry(pitch) Rx(roll), (3, 3)."""
    return rpy_deg_to_matrix(math.degrees(yaw_rad), math.degrees(pitch_rad),
                             math.degrees(roll_rad))


def matrix_to_euler(R: np.ndarray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) rad of a rotation matrix, intrinsic z-y'-x'' (pitch in [-90, 90])."""
    R = np.asarray(R, float)
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    return math.atan2(R[1, 0], R[0, 0]), pitch, math.atan2(R[2, 1], R[2, 2])


def matrix_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Hamilton convention, as
    MAVLink's: R maps gimbal-frame vectors into the base frame)."""
    R = np.asarray(R, float)
    # Shepperd's method: divide by the largest of the four diagonal combinations (no 0/0).
    t = (R[0, 0] + R[1, 1] + R[2, 2], R[0, 0], R[1, 1], R[2, 2])
    i = int(np.argmax(t))
    if i == 0:
        s = 2.0 * math.sqrt(max(1.0 + t[0], 0.0))
        q = (0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s)
    elif i == 1:
        s = 2.0 * math.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0))
        q = ((R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s)
    elif i == 2:
        s = 2.0 * math.sqrt(max(1.0 - R[0, 0] + R[1, 1] - R[2, 2], 0.0))
        q = ((R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 - R[0, 0] - R[1, 1] + R[2, 2], 0.0))
        q = ((R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s)
    n = math.sqrt(sum(v * v for v in q))
    sign = -1.0 if q[0] < 0 else 1.0
    return tuple(sign * v / n for v in q)


def quaternion_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a quaternion (w, x, y, z) (normalized here; AttitudeError when its
    norm is not finite and positive)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (math.isfinite(n) and n > 1e-6):
        raise AttitudeError(f"expected a quaternion of non-zero finite norm, got {tuple(q)}")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


class AttitudeKinematics:
    """Joint angles <-> the camera's attitude relative to the base (module docstring)."""

    def __init__(self, cfg: Config):
        mount = cfg.kinematics.camera_mount
        self.cRe = homogeneous(rpy_deg_to_matrix(*mount.rpy_deg), np.zeros(3))[:3, :3]
        self.lower_rad = np.radians(cfg.kinematics.joint_lower_deg)
        self.upper_rad = np.radians(cfg.kinematics.joint_upper_deg)

    def attitude(self, q_rad) -> np.ndarray:
        """bRg (3, 3) at joint angles q (rad)."""
        R0c = base_to_ee_rotation(np.asarray(q_rad, float)) @ self.cRe.T
        return _F @ R0c @ _P

    def joints_unchecked(self, R_bg: np.ndarray) -> np.ndarray:
        """The joint angles (rad) that give attitude bRg, whatever the joint limits."""
        R0e = _F @ np.asarray(R_bg, float) @ _P.T @ self.cRe
        q2 = math.atan2(math.hypot(R0e[0, 2], R0e[1, 2]), R0e[2, 2])
        if math.sin(q2) < 1e-9:
            # gimbal lock (optical axis along the yaw axis): only q1 + q3 is defined
            q1 = 0.0
            q3 = math.atan2(R0e[1, 0], R0e[0, 0])
        else:
            q1 = math.atan2(R0e[1, 2], R0e[0, 2])
            q3 = math.atan2(R0e[2, 1], -R0e[2, 0])
        return np.array([q1, q2, q3])

    def inside(self, q_rad: np.ndarray) -> np.ndarray:
        """(3,) bool: each joint within its limits."""
        return (q_rad >= self.lower_rad - _LIMIT_TOL_RAD) & (q_rad <= self.upper_rad + _LIMIT_TOL_RAD)

    def joints_for_attitude(self, R_bg: np.ndarray) -> np.ndarray:
        """The joint angles (rad) of attitude bRg; AttitudeError naming the joint when one
        is outside its limits (never clamped)."""
        q = self.joints_unchecked(R_bg)
        ok = self.inside(q)
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            names = ("yaw (q1)", "pitch (q2)", "roll (q3)")
            raise AttitudeError(
                f"needs joint {names[i]} at {math.degrees(q[i]):.1f} deg, outside its range "
                f"[{math.degrees(self.lower_rad[i]):g}, {math.degrees(self.upper_rad[i]):g}] deg")
        return q

    def euler_limits_rad(self) -> dict[str, tuple[float, float]]:
        """Attitude ranges (rad) reachable from the home roll and pitch: yaw from the yaw
        joint, pitch from the pitch joint (q2 = 90 deg is level), roll from the roll joint.
        (GIMBAL_MANAGER_INFORMATION's min/max; the exact test is joints_for_attitude.)"""
        lo, hi = self.lower_rad, self.upper_rad
        half = 0.5 * math.pi
        return {"yaw": (-hi[0], -lo[0]), "pitch": (half - hi[1], half - lo[1]),
                "roll": (lo[2], hi[2])}


@dataclass(frozen=True)
class AttitudeGoal:
    """What the MAVLink (or socket) command asked for: an attitude, or rates."""

    R_bg: Optional[np.ndarray] = None              # goal attitude (None: a rate command)
    rates_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)   # yaw, pitch, roll rates


class AttitudeMove:
    """A planned move to a commanded attitude (or a rate move); see the module docstring.

    Use: :meth:`start` (or :meth:`start_rates`) with the current setpoint, then :meth:`step`
    every frame with the frame's exposure time; :attr:`phase`, :attr:`done`,
    :attr:`planned_time_s`, :attr:`q_goal` after each step.
    """

    def __init__(self, cfg: Config):
        self.cfg = cfg.modes.slew
        self.kin = AttitudeKinematics(cfg)
        self.wrist = Wrist(cfg)
        self.reset(self.wrist.home_rad, 0.0)

    def reset(self, q_cmd_rad, t_s: float = 0.0) -> None:
        self.q_cmd = np.array(q_cmd_rad, float)
        self.phase = "idle"
        self.t_start_s = float(t_s)
        self.t_done_s: Optional[float] = None
        self.plan: Optional[GeodesicPlan] = None
        self.q_goal: Optional[np.ndarray] = None
        self._R_start = self.kin.attitude(self.q_cmd)
        self._euler = np.array(matrix_to_euler(self._R_start))
        self._rates = np.zeros(3)

    @property
    def active(self) -> bool:
        return self.phase in ("move", "rate")

    @property
    def done(self) -> bool:
        return self.phase == "done"

    @property
    def planned_time_s(self) -> float:
        """Duration of the planned move (s); 0 before one, NaN for a rate move."""
        if self.phase == "rate":
            return math.nan
        return self.plan.duration_s if self.plan is not None else 0.0

    def start(self, R_goal_bg: np.ndarray, q_cmd_rad, t_s: float) -> float:
        """Plan the move from setpoint q_cmd_rad to attitude R_goal_bg at (exposure) time t_s;
        returns the planned duration (s). AttitudeError when the goal is out of reach."""
        q_goal = self.kin.joints_for_attitude(R_goal_bg)
        self.reset(q_cmd_rad, t_s)
        # the plan is a camera rotation: R = c_goal <- c_start in any frame fixed to the camera
        self.plan = plan_geodesic(np.asarray(R_goal_bg, float).T @ self._R_start, t_s, self.cfg)
        self.q_goal = q_goal
        self.phase = "move"
        return self.plan.duration_s

    def start_rates(self, rates_rad_s, q_cmd_rad, t_s: float) -> None:
        """Move the attitude target at (yaw, pitch, roll) rates (rad/s), each axis stopping at
        its joint limit, until the next command."""
        self.reset(q_cmd_rad, t_s)
        self._rates = np.array(rates_rad_s, float)
        self._t_rate = float(t_s)
        self.phase = "rate"

    def cancel(self) -> None:
        if self.active:
            self.phase = "idle"

    def step(self, t_s: float, dt_s: float) -> ControlOutput:
        """One frame at exposure time t_s: the setpoint ``modes.slew.lead_s`` ahead on the
        plan, with its rate for the firmware to extrapolate."""
        if self.phase == "move":
            return self._move_step(float(t_s))
        if self.phase == "rate":
            return self._rate_step(float(t_s), float(dt_s))
        return hold_output(self.wrist, self.q_cmd)

    def _joints_on_plan(self, t_s: float) -> np.ndarray:
        # plan.rotation is c_start R c(t) in the frame the plan was made in (bRg here)
        R = self._R_start @ self.plan.rotation(t_s)
        return self.kin.joints_unchecked(R)

    def _move_step(self, t_s: float) -> ControlOutput:
        t_ff = t_s + self.cfg.lead_s
        q = self._joints_on_plan(t_ff)
        q_next = self._joints_on_plan(t_ff + _RATE_STEP_S)
        rate = (q_next - q) / _RATE_STEP_S
        q, at_limit = self.wrist.clamp(q)
        self.q_cmd = q
        if t_s >= self.plan.end_s + self.cfg.settle_s:
            self.q_cmd, _ = self.wrist.clamp(self.q_goal)
            self.phase = "done"
            self.t_done_s = t_s
            rate = np.zeros(3)
        elif t_ff >= self.plan.end_s:
            rate = np.zeros(3)
        return make_output(self.q_cmd, rate, at_limit, 0.0, math.nan, q_rate_rad_s=rate,
                           horizon_s=self.cfg.lead_s)

    def _rate_step(self, t_s: float, dt_s: float) -> ControlOutput:
        # Advance each Euler angle of the target by its rate; an axis whose advance would
        # leave the joint range stops where it is (the others go on).
        e = self._euler.copy()
        for i in range(3):
            if self._rates[i] == 0.0:
                continue
            trial = e.copy()
            trial[i] += self._rates[i] * dt_s
            q = self.kin.joints_unchecked(euler_to_matrix(*trial))
            if self.kin.inside(q).all():
                e = trial
        q_prev = self.q_cmd
        self._euler = e
        q = self.kin.joints_unchecked(euler_to_matrix(*e))
        q, at_limit = self.wrist.clamp(q)
        rate = (q - q_prev) / dt_s if dt_s > 0 else np.zeros(3)
        self.q_cmd = q
        return make_output(q, rate, at_limit, 0.0, math.nan, q_rate_rad_s=rate)


def attitude_error_deg(kin: AttitudeKinematics, q_rad, R_goal_bg) -> float:
    """Angle (deg) between the attitude at joints q and a goal attitude."""
    return math.degrees(float(rotation_angle(np.asarray(R_goal_bg, float).T @ kin.attitude(q_rad))))
