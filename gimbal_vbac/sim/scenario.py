"""The ground truth of the control modes in a simulated run, and the slew scenario.

:class:`ModeScenario` watches every frame of a run (the exposure time, the true joint angles and
the true camera orientation, from the world) and keeps what each mode's report needs: the error
to the reference pose (``--initial-offset-deg``, DCT), the true image position of the centre
target, the camera orientation along a slew. For ``sim --mode slew --slew-yaw-deg D`` it also
runs the scenario: lock, save the view, point the joints away by D deg of yaw, slew back.
"""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np

from ..config import Config
from ..control.kinematics import rotation_angle
from ..modes import centre_report, dct_report, slew_report
from ..modes.follow import follow_report
from .world import SimWorld

__all__ = ["ModeScenario", "ray_to_walls", "SLEW_SAVE_AFTER_LOCK_S", "SLEW_START_AFTER_MOVE_S"]

# --slew-yaw-deg: the start view is saved this long after the first lock, and the slew back
# starts this long after the pointing-away move ended (servos settled). A user holds the view
# a moment before saving it; 2 s also lets the hold law confirm its timing estimate, so its
# prediction is at the full level, as it would be in use (docs/control.md, "Robustness"),
# and puts the slew in the hand's full motion (the profiles ease in over the first 1.5 s).
SLEW_SAVE_AFTER_LOCK_S = 2.0
SLEW_START_AFTER_MOVE_S = 0.3
# Centring error counts from this long after the target was taken (the PI law's pull-in).
CENTRE_SETTLE_S = 0.5
DCT_TOLERANCE_DEG = 0.2
# the slew has arrived within this of the saved view (slew_report)
SLEW_TOLERANCE_DEG = 0.2


def ray_to_walls(o: np.ndarray, d: np.ndarray, D: float) -> np.ndarray:
    """First intersection of rays o + t d (d: (N, 3)) with the scene cube |x|_inf = D (m)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (D - o) / d, np.where(d < 0, (-D - o) / d, np.inf))
    return o + d * t.min(1, keepdims=True)


class ModeScenario:
    """Per-frame ground truth of the active mode; :meth:`attach` the controller before the run.

    initial_offset_deg: the run starts that far (yaw) off the reference pose (home); every
    mode then reports final_error_deg to it. slew_yaw_deg: the slew scenario (slew mode only).
    """

    def __init__(self, world: SimWorld, cfg: Config, *, initial_offset_deg: Optional[float],
                 slew_yaw_deg: Optional[float]):
        self.world = world
        self.mode = cfg.control.mode
        self.q_home = np.radians(cfg.kinematics.home_deg)
        # the reference pose: the camera at home at t = 0, where the DCT reference image is
        # rendered (in the world: on a moving base the home joints look elsewhere later)
        self.R_ref0 = world.camera_rotation(0.0, self.q_home)
        self.initial_offset_deg = initial_offset_deg
        self.slew_yaw_deg = slew_yaw_deg
        self.controller: Any = None
        self.ref_err: list[float] = []          # deg, to the view at the reference pose
        self.dct_err: list[float] = []          # the same while DCT servoing drives
        self.centre_px: list[tuple[float, float]] = []   # (t_exp, error px or NaN)
        self._X_target: Optional[np.ndarray] = None      # the target's world point (1, 3) m
        self._point_px: Optional[np.ndarray] = None      # where the centre law keeps it, px
        self.t_target: Optional[float] = None
        # the slew scenario
        self.stage = "wait_lock"
        self._t_stage: Optional[float] = None
        self.R_goal: Optional[np.ndarray] = None
        self.t_slew: Optional[float] = None
        self.slew_t: list[float] = []
        self.slew_R: list[np.ndarray] = []
        # hold and follow: the true camera and the hand (the gimbal at home) from the lock on
        self.follow_t: list[float] = []
        self.follow_R_cam: list[np.ndarray] = []
        self.follow_R_hand: list[np.ndarray] = []
        self.follow_phi: list[np.ndarray] = []          # the follow law's phi, deg
        self.follow_offset: list[np.ndarray] = []       # its joint offsets, deg

    def attach(self, controller) -> None:
        self.controller = controller

    # ------------------------------------------------------------------ per frame

    def on_frame(self, t_exp: float, q: np.ndarray, R_wc: np.ndarray) -> None:
        """A frame exposed at t_exp (s) with true joints q (rad) and orientation R_wc."""
        if self.initial_offset_deg is not None or self.mode == "dct":
            self._reference_error(t_exp, R_wc)
        if self.mode == "centre" and self.controller.modes.selector.acquired:
            self._centre_truth(t_exp, q)
        if self.mode == "slew" and self.slew_yaw_deg is not None:
            self._slew_step(t_exp, R_wc)
        if self.mode in ("hold", "follow") and self.controller.stats.locks > 0:
            self.follow_t.append(t_exp)
            self.follow_R_cam.append(R_wc)
            self.follow_R_hand.append(self.world.camera_rotation(t_exp, self.q_home))
            f = self.controller.modes.follow
            self.follow_phi.append(np.degrees(f.phi_rad))
            self.follow_offset.append(np.degrees(f.offset_rad))

    def _reference_error(self, t_exp: float, R_wc: np.ndarray) -> None:
        e = math.degrees(rotation_angle(self.R_ref0.T @ R_wc))
        self.ref_err.append(e)
        if self.mode == "dct" and self.controller.modes.dct_active:
            self.dct_err.append(e)

    def _centre_truth(self, t_exp: float, q: np.ndarray) -> None:
        modes = self.controller.modes
        if self._X_target is None:
            # The target's world point: the ray through where the selector sees it now.
            wMc = self.world.camera_pose(t_exp, q)
            p = modes.selector.last_point_norm
            d = np.array([[p[0], p[1], 1.0]]) @ wMc[:3, :3].T
            self._X_target = ray_to_walls(wMc[:3, 3], d, self.world.scene.half_size_m)
            self.t_target = t_exp
            camera = self.controller.camera_capture
            self._point_px = camera.project(modes.controller("centre").point.reshape(1, 2))[0]
        px, vis = self.world.project_points(self._X_target, t_exp, q)
        err = float(np.hypot(*(px[0] - self._point_px))) if vis[0] else math.nan
        self.centre_px.append((t_exp, err))

    # ------------------------------------------------------------------ the slew scenario

    def _slew_step(self, t_exp: float, R_wc: np.ndarray) -> None:
        next_stage = self._SLEW_STAGES[self.stage](self, t_exp, R_wc)
        if next_stage is not None:
            self.stage, self._t_stage = next_stage, t_exp
        if self.t_slew is not None:
            self.slew_t.append(t_exp)
            self.slew_R.append(R_wc)

    def _wait_lock(self, t_exp, R_wc) -> Optional[str]:
        return "locked" if self.controller.state.value == "HOLD" else None

    def _locked(self, t_exp, R_wc) -> Optional[str]:
        if t_exp - self._t_stage < SLEW_SAVE_AFTER_LOCK_S:
            return None
        c = self.controller
        c.modes.save_view("start")
        self.R_goal = R_wc
        c.move_joints(c.core.q_cmd + np.radians([self.slew_yaw_deg, 0.0, 0.0]))
        return "moving"

    def _moving(self, t_exp, R_wc) -> Optional[str]:
        return "moved" if self.controller.state.value == "IDLE" else None

    def _moved(self, t_exp, R_wc) -> Optional[str]:
        if t_exp - self._t_stage < SLEW_START_AFTER_MOVE_S:
            return None
        self.controller.modes.goto_view("start")
        self.t_slew = t_exp
        return "slewing"

    def _slewing(self, t_exp, R_wc) -> Optional[str]:
        return None

    _SLEW_STAGES = {"wait_lock": _wait_lock, "locked": _locked, "moving": _moving,
                    "moved": _moved, "slewing": _slewing}

    # ------------------------------------------------------------------ report

    def report(self) -> dict[str, Any]:
        """The mode's fields of the sim report."""
        r: dict[str, Any] = {}
        modes = self.controller.modes
        if self.initial_offset_deg is not None:
            r["initial_offset_deg"] = float(self.initial_offset_deg)
            r["final_error_deg"] = self.ref_err[-1] if self.ref_err else None
        if self.mode == "dct":
            r.update(dct_report(self.dct_err, tolerance_deg=DCT_TOLERANCE_DEG))
            ctl = modes.controller("dct")
            r["dct_converged"] = bool(ctl.converged)
            r["dct_phase"] = ctl.phase
            # the base moved faster than DCT servoing could follow (the controller's own
            # judgement, from its estimate; docs/modes.md)
            r["dct_lost_s"] = round(float(ctl.lost_s), 3)
            r["dct_lost_count"] = int(ctl.lost_count)
            r["dct_reason"] = ctl.reason
        elif self.mode == "slew":
            ctl = modes.controller("slew")
            if self.t_slew is not None:
                r.update(slew_report(self.slew_t, self.slew_R, self.R_goal, self.t_slew,
                                     ctl.planned_time_s, tolerance_deg=SLEW_TOLERANCE_DEG))
                r["slew_phase"] = ctl.phase
                r["slew_reason"] = ctl.reason
                r["slew_corrections"] = int(ctl.corrections)
            else:
                r.update({"slew_time_s": None, "settled_s": None, "planned_time_s": None,
                          "final_error_deg": None, "final_rms_deg": None,
                          "last_error_deg": None, "overshoot_deg": None, "slew_phase": ctl.phase,
                          "slew_reason": "no slew (--slew-yaw-deg not given, or no lock)"})
        elif self.mode in ("hold", "follow"):
            axes = modes.follow.axes if self.mode == "follow" else np.zeros(3, bool)
            rep = follow_report(self.follow_t, self.follow_R_hand, self.follow_R_cam, axes,
                                phi_deg=self.follow_phi, offset_deg=self.follow_offset,
                                deadband_deg=self.controller.cfg.control.follow.deadband_deg)
            if self.mode == "follow":
                r.update(rep)
            else:
                r["held_rms_deg"] = rep["held_rms_deg"]
        elif self.mode == "centre":
            t0 = self.t_target
            errs = [e for t, e in self.centre_px if t0 is not None and t - t0 >= CENTRE_SETTLE_S]
            r.update(centre_report(errs))
        return r
