"""Joint angles from the tracked homography (pure; docs/identify.md, "What is measured").

The tracker's homography of normalized coordinates, current -> reference, is the camera's
rotation up to scale for a camera that only rotates: ``H ~ R_ref<-cur``. The wrist offset
also translates the camera, a parallax of about L / Z = 1.5 % of the image motion at 2 m;
:func:`joint_axes` corrects for it with the depth estimate (``control.depth_m``).

When one joint j moves and the other two hold, the camera turns about one axis fixed in the
reference camera frame, by exactly the joint's angle (yaw turns about the base z axis, roll
about the end-effector z axis, pitch about an axis fixed in the frame after yaw): ``R_ref<-cur
= exp(dq_j [a_j]x)``, with a_j the j-th column of the angular rows of cVe eJe(q_ref) (the
camera's angular velocity, in its own frame, per unit joint rate). So the rotation vector of
H is ``a_j dq_j``: its component along a_j is the joint's angle, and the rest -- the part no
joint of ours made -- is how much the view moved on its own (a base that is not still).

Angles in rad, rotation vectors in the reference camera frame.
"""

from __future__ import annotations

import math

import numpy as np

from ..control.kinematics import so3_log
from ..control.wrist import Wrist

__all__ = ["rotation_from_homography", "joint_axes", "JointProjector"]


def rotation_from_homography(H: np.ndarray) -> np.ndarray | None:
    """The rotation closest to a homography of normalized coordinates (3, 3), or None when
    it is degenerate (det ~ 0, or a reflection)."""
    H = np.asarray(H, float)
    d = np.linalg.det(H)
    if not np.isfinite(d) or abs(d) < 1e-12:
        return None
    M = H / np.cbrt(d)
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        return None
    return R


def joint_axes(wrist: Wrist, q_ref_rad: np.ndarray, depth_m: float | None = None
               ) -> np.ndarray:
    """(3, 3): column j is the rotation vector the homography shows per radian of joint j at
    q_ref, in the camera frame: the joint's axis a_j (the angular rows of cVe eJe), plus, for
    a scene at ``depth_m``, the part of the camera's translation v the rotation takes up. For
    a plane facing the camera, v adds v / Z to H's third column only, and the rotation
    closest to H (Frobenius) is the antisymmetric part: it takes up half of it, as a rotation
    (-v_y, v_x, 0) / (2 Z). With the 3 cm wrist offset at 2 m that is 0.75 % of yaw and pitch
    (measured on the simulator: 0.87 and 0.95 % uncorrected, 0.12 and 0.19 % corrected; roll
    does not translate). None: no parallax correction."""
    J = np.array(wrist.camera_jacobian(np.asarray(q_ref_rad, float)))
    A = J[3:6, :].copy()
    if depth_m:
        A[0, :] += -0.5 * J[1, :] / depth_m
        A[1, :] += 0.5 * J[0, :] / depth_m
    return A


class JointProjector:
    """Rotation vectors of homographies -> (joint angle along a_j, off-axis angle), rad."""

    def __init__(self, wrist: Wrist, q_ref_rad: np.ndarray, depth_m: float | None = None):
        self.axes = joint_axes(wrist, q_ref_rad, depth_m)

    def rotvec(self, H_cur_to_ref: np.ndarray) -> np.ndarray | None:
        R = rotation_from_homography(H_cur_to_ref)
        return None if R is None else so3_log(R)

    def split(self, rotvec: np.ndarray, joint: int) -> tuple[float, float]:
        """(angle about joint ``joint``'s axis, the norm of the rest), rad."""
        a = self.axes[:, joint]
        along = float(rotvec @ a) / float(a @ a)
        rest = rotvec - along * a
        return along, math.sqrt(float(rest @ rest))
