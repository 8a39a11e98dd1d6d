"""Fault supervision of the controller's inputs and outputs (pure, no I/O; docs/control.md,
"Faults").

Each piece watches one thing the control law cannot see for itself:

- :class:`FrameGate`: frames whose capture stamp does not increase are dropped (a driver or
  clock bug would otherwise run the law with negative time steps, and the setpoints to the
  joint limits);
- :class:`FreezeDetector`: a camera that delivers the same image again and again with fresh
  stamps, or an image that does not move while the servo estimate says the gimbal did;
- :class:`ResumeLimiter`: after any fault the first setpoints approach the law's from the
  servos' held pose at a bounded speed, never as a jump.

Times in seconds on the controller clock, angles in rad.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Optional

import numpy as np

from ..control.output import ControlOutput

__all__ = ["FrameGate", "FreezeDetector", "ResumeLimiter"]


class FrameGate:
    """Passes frames whose capture stamps are plausible; counts the others (``stale``).

    Refused: a stamp not after the last one admitted, and a stamp whose age on arrival
    (now - stamp) exceeds the usual age by more than AGE_JUMP_S -- a clock fault that stamps
    frames in the past but increasing again would otherwise run the law with the wrong
    exposure times. A new usual age is accepted after REANCHOR_S of such frames (the source's
    clock really moved; logged by the controller through ``reanchored``).
    """

    AGE_JUMP_S = 0.2
    REANCHOR_S = 1.0

    def __init__(self) -> None:
        self.t_last: Optional[float] = None
        self.stale = 0
        self.reanchored = 0
        self._age: Optional[float] = None          # usual now - stamp, s (smoothed)
        self._t_first_stale: Optional[float] = None

    def admit(self, t_capture_s: float, t_now_s: float) -> bool:
        ok = math.isfinite(t_capture_s) and (self.t_last is None or t_capture_s > self.t_last)
        age = t_now_s - t_capture_s
        if ok and self._age is not None and age - self._age > self.AGE_JUMP_S:
            if self._t_first_stale is None:
                self._t_first_stale = t_now_s
            if t_now_s - self._t_first_stale < self.REANCHOR_S:
                ok = False
            else:
                self.reanchored += 1
                self._age = age
        if not ok:
            self.stale += 1
            return False
        self._t_first_stale = None
        self.t_last = t_capture_s
        self._age = age if self._age is None else 0.9 * self._age + 0.1 * age
        return True


class FreezeDetector:
    """A frozen camera: the image content unchanged for ``window_s``, or the tracked features
    standing still (their centroid within ``still_px``, well below a live tracker's noise)
    over ``window_s`` while the servo estimate moved by more than ``min_motion_rad``. (Holding
    the view on a moving base keeps the features near their place, but not to a twentieth of a
    pixel: sensor noise alone moves a live tracker's centroid more.)

    Content: a sparse grid of pixels (every 16th row and column, ~1200 of a VGA frame)
    compared bytewise: a live sensor's noise changes them every frame, a repeated buffer
    does not. Cheap enough for every frame (~5 us).
    """

    STRIDE = 16
    MIN_FRAMES = 4

    def __init__(self, window_s: float = 0.2, min_motion_rad: float = math.radians(1.5),
                 still_px: float = 0.05):
        self.window_s = float(window_s)
        self.min_motion_rad = float(min_motion_rad)
        self.still_px = float(still_px)
        self._last_sig: Optional[bytes] = None
        self._t_same_since: Optional[float] = None
        self._motion: deque[tuple[float, np.ndarray, Optional[np.ndarray]]] = deque()
        self.reason = ""

    def reset(self) -> None:
        self._last_sig = None
        self._t_same_since = None
        self._motion.clear()
        self.reason = ""

    def observe(self, t_s: float, image: np.ndarray, q_est_rad: np.ndarray,
                feature_centroid_px: Optional[np.ndarray]) -> bool:
        """A frame at t_s (its stamp): True when the camera is frozen (``reason`` says why)."""
        sig = image[::self.STRIDE, ::self.STRIDE].tobytes()
        if sig == self._last_sig:
            if self._t_same_since is None:
                self._t_same_since = t_s
        else:
            self._t_same_since = None
        self._last_sig = sig
        if self._t_same_since is not None and t_s - self._t_same_since >= self.window_s:
            self.reason = f"the same image for {t_s - self._t_same_since:.2f} s"
            return True
        m = self._motion
        if feature_centroid_px is None:
            m.clear()                         # the motion check needs a tracked view throughout
            return False
        m.append((t_s, np.array(q_est_rad, float), np.array(feature_centroid_px, float)))
        while len(m) > 2 and m[1][0] <= t_s - self.window_s:
            m.popleft()
        t0, q0, c0 = m[0]
        # at least MIN_FRAMES in the window: after a gap in the frames (a stalled host) two
        # frames alone would be the two-ends comparison again
        if t_s - t0 >= self.window_s and len(m) >= self.MIN_FRAMES:
            moved = float(np.max(np.abs(m[-1][1] - q0)))
            # the centroid's largest excursion from the window's start over every frame of
            # the window: a live hold loop's centroid can come back to within 0.05 px of where
            # it was 0.2 s ago by chance (seen after a host stall on the handheld base), a
            # repeated buffer's stays put on every frame
            shift = max(math.hypot(c[0] - c0[0], c[1] - c0[1]) for _, _, c in m)
            if moved > self.min_motion_rad and shift < self.still_px:
                self.reason = (f"the image did not move ({shift:.2f} px) while the servos moved "
                               f"{math.degrees(moved):.1f} deg in {t_s - t0:.2f} s")
                return True
        return False


class ResumeLimiter:
    """After a fault: each setpoint moves at most ``speed_rad_s`` * dt from the previous one
    sent, from the held pose on, for at least ``min_s`` and until it has caught up with what
    the law asks (the law's first corrections after a gap are its largest)."""

    def __init__(self, speed_rad_s: float, min_s: float = 0.5):
        self.speed_rad_s = float(speed_rad_s)
        self.min_s = float(min_s)
        self._q: Optional[np.ndarray] = None
        self._left_s = 0.0

    @property
    def active(self) -> bool:
        return self._q is not None

    def arm(self, q_held_rad: np.ndarray) -> None:
        self._q = np.array(q_held_rad, float)
        self._left_s = self.min_s

    def disarm(self) -> None:
        self._q = None

    def apply(self, out: ControlOutput, dt_s: float) -> ControlOutput:
        """The limited output (the law's own once caught up)."""
        if self._q is None:
            return out
        step = self.speed_rad_s * max(dt_s, 0.0)
        self._left_s -= max(dt_s, 0.0)
        d = out.q_cmd_rad - self._q
        if float(np.max(np.abs(d))) <= step and self._left_s <= 0:
            self._q = None                    # caught up: the law's setpoint from now on
            return out
        move = np.clip(d, -step, step)
        self._q = self._q + move
        return ControlOutput(self._q.copy(), move / max(dt_s, 1e-6), np.zeros(3), out.at_limit,
                             out.gain, out.error_norm, 0.0)
