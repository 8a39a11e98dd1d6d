"""The control modes inside the controller's state machine (docs/modes.md).

:class:`ModeRunner` owns what the modes need between frames: which mode is on, the cached
mode controllers, the centre target (:class:`TargetSelector`), the saved views, and whether
a slew or DCT servoing is under way. The controller (:class:`gimbal_vbac.service.controller.Controller`)
keeps the state machine and asks the runner, frame by frame and command by command, whether
a mode drives the setpoint. The runner works through a narrow :class:`ModeHost`: the
controller's control core and tracker, its clock and its state.
"""

from __future__ import annotations

import logging
import math
from typing import Any, Callable, Optional, Protocol

import numpy as np

from ..camera.model import CameraModel
from ..clock import Clock
from ..config import Config
from ..control.core import ControlCore
from ..control.disturbance import DisturbanceFit, LoopTiming
from ..control.output import ControlOutput
from ..camera.frames import Frame
from ..telemetry import CommandResult, State
from ..vision.tracker import FeatureTracker, LockError, TrackResult
from . import MODES, controller_for
from .centre import CentreController, TargetError, TargetSelector
from .attitude import AttitudeMove, euler_to_matrix
from .dct import DctController
from .follow import FollowController
from .slew import SlewController
from .views import ViewError, ViewStore, make_view

log = logging.getLogger(__name__)

__all__ = ["ModeHost", "ModeRunner"]


class ModeHost(Protocol):
    """What the modes use of the controller."""

    cfg: Config
    core: ControlCore
    tracker: FeatureTracker
    clock: Clock
    state: State

    @property
    def link_ready(self) -> bool:
        """The servos take setpoints (link up, failsafe cleared, enabled)."""
        ...

    @property
    def last_image(self) -> Optional[np.ndarray]:
        """The latest capture frame (grey), None before the first."""
        ...

    def set_state(self, state: State, why: str) -> None: ...

    def move_joints(self, q_rad: np.ndarray) -> None:
        """A host-side joint move to q_rad (state HOME), then IDLE."""
        ...

    def count_lock(self) -> None:
        """A new tracker reference was taken (the run's lock count)."""
        ...


class ModeRunner:
    """The active control mode and its lifecycle; see the module docstring.

    camera: the calibration at the capture size (the mode controllers work on capture px).
    ``log`` lists (time, event, detail) of the mode events, for the simulator's report.
    ``dct_reference``: the image DCT servos to (the sim renders it at the reference pose);
    None: the current frame on entering the mode.
    """

    def __init__(self, host: ModeHost, camera: CameraModel):
        self.host = host
        cfg = host.cfg
        self.cfg = cfg
        self.camera = camera
        self.mode = cfg.control.mode
        self._ctls: dict[str, Any] = {}
        self.selector = TargetSelector(cfg, camera)
        self.views = ViewStore(cfg.modes.views.directory)
        self.view_names: tuple[str, ...] = ()
        self.refresh_views()
        self.slewing = False              # a goto_view is running (SlewController drives)
        self.dct_active = False           # the DCT controller drives (state HOLD)
        self.dct_pending = False          # take the next frame as the DCT reference
        self.dct_reference: Optional[np.ndarray] = None
        self._view_reference: Optional[np.ndarray] = None   # a goto_view's image, used once
        self.reason = ""                  # why the last slew failed, for telemetry
        self._slew_carry = False
        self._centre_carry = False
        self.log: list[tuple[float, str, str]] = []
        # commanded attitudes (MAVLink, set_attitude) and the follow mode's axes
        self.attitude = AttitudeMove(cfg)
        self.moving = False               # an attitude move (or rate move) drives
        self.follow = FollowController(cfg)

    # ------------------------------------------------------------------ per frame

    def controller(self, mode: Optional[str] = None):
        """The (cached) controller of ``mode`` (default: the current one); None for hold."""
        mode = self.mode if mode is None else mode
        if mode in ("hold", "follow"):
            return None
        if mode not in self._ctls:
            self._ctls[mode] = controller_for(self.cfg, self.camera, mode)
        return self._ctls[mode]

    def owns_state(self, state: State) -> bool:
        """A slew or DCT servoing drives this frame and runs its own states (the controller's
        state machine waits)."""
        if state in (State.FAULT, State.HOME):
            return False
        if self.slewing or self.moving:
            return True
        return self.mode == "dct" and (self.dct_active or (self._dct_wanted(state)
                                                           and self.host.link_ready))

    def step(self, res: TrackResult, frame: Frame, dt: float,
             owns_frame: bool) -> Optional[ControlOutput]:
        """This frame's setpoint when a mode drives, None when the hold law does. Called after
        the state transitions; ``owns_frame``: :meth:`owns_state` at the frame's start (then
        a slew or DCT servoing drives), else a centre target in HOLD does."""
        if owns_frame:
            if self.moving:
                return self._attitude_step(frame, dt)
            return self._slew_step(res, frame, dt) if self.slewing else self._dct_step(frame, dt)
        if self.centring and self.host.state is State.HOLD:
            return self._centre_step(res, frame, dt)
        if self.mode == "follow" and self.host.state is State.HOLD and res.locked \
                and not res.lost and res.n >= 3:
            return self._follow_step(res, frame, dt)
        return None

    @property
    def centring(self) -> bool:
        """Centre mode with a target: the centre law, not the hold law, drives in HOLD."""
        return self.mode == "centre" and self.selector.acquired

    def _event(self, event: str, detail: str = "") -> None:
        self.log.append((self.host.clock.now(), event, detail))

    # A mode starting while the hold law holds carries on its disturbance estimate when the
    # law's newest sample is at most this old (s); else it starts from rest.
    CARRY_MAX_AGE_S = 0.1

    def _timing(self, frame: Frame) -> LoopTiming:
        """The loop's timing for this frame, as the hold law sees it: the exposure time from
        the online camera-latency estimate, the servo estimate then, the prediction horizon
        (the measured pipeline latency + actuation delay + servo lag) and the hold law's
        prediction level (docs/control.md)."""
        core = self.host.core
        now = self.host.clock.now()
        core.servo.advance(now)             # as ControlCore.step: the estimate's history
        t_exp = frame.t_capture_s - core.camera_latency_s
        ff = self.cfg.control.feedforward
        law = core.law_impl
        accel_f = rate_f = horizon_f = 1.0
        levels = getattr(law, "LEVELS", None)
        guard = getattr(law, "guard", None)
        if levels is not None and guard is not None and guard.diverged:
            # the hold law's guard has seen this plant diverge and stepped down for good: a
            # mode does not predict harder than the level the guard found safe. Otherwise
            # the full prediction (a plan moves the view on purpose; the guard's own climb
            # from the rate level judges the hold law's q*, not a mode's, whose q* from a
            # target's few features is noisier).
            _, accel_f, rate_f, horizon_f = levels[law.level]
        horizon = horizon_f * ((now - t_exp) + ff.actuation_delay_s + core.servo.equivalent_lag_s) \
            if ff.latency_compensation else 0.0
        return LoopTiming(t_exp, core.servo.at(t_exp), horizon, accel_f, rate_f)

    def _law_disturbance(self) -> Optional[DisturbanceFit]:
        return getattr(self.host.core.law_impl, "disturbance", None)

    def _carry_in(self, ctl, t_exp: float) -> None:
        """A mode starts: its follower carries on the hold law's disturbance estimate when the
        law was holding just now (a base in motion keeps being cancelled), else from rest."""
        follower = getattr(ctl, "follower", None)
        if follower is None:
            return
        follower.reset(self.host.core.q_cmd)
        # The law's timing estimator learns from the law's own q* only (a mode's q* -- a
        # target's few features, a plan -- is not the same signal: fed to it, a centring on the
        # sine base moved the latency estimate from 22 to 11 ms): its history stops here.
        est = getattr(self.host.core.law_impl, "estimator", None)
        if est is not None:
            est.reset()
        fit = self._law_disturbance()
        if fit is not None and fit.t_s is not None and len(fit.window) >= 3 and \
                t_exp - fit.t_s <= self.CARRY_MAX_AGE_S:
            follower.continue_from(fit)

    def _hand_back(self, ctl, t: float, offset=None) -> None:
        """The hold law takes the setpoint back from mode ``ctl`` where it is, moving as it
        moves (the servo estimate keeps the setpoints sent), with the mode's disturbance
        estimate shifted by ``offset`` into the law's terms (None: start from rest)."""
        core = self.host.core
        follower = getattr(ctl, "follower", None)
        q_rate = getattr(ctl, "q_rate", np.zeros(3))
        fit = follower.fit if (follower is not None and offset is not None) else None
        core.handover(np.array(ctl.q_cmd, float), np.array(q_rate, float), t, fit, offset)

    def _centre_step(self, res: TrackResult, frame: Frame, dt: float) -> ControlOutput:
        ctl: CentreController = self.controller("centre")
        timing = self._timing(frame)
        if self._centre_carry:
            self._centre_carry = False
            self._carry_in(ctl, timing.t_exp_s)
        out = self.host.core.adopt(ctl.step(self.selector.locate(res, frame.image),
                                            timing.t_exp_s, dt, timing, res))
        return out

    def _follow_step(self, res: TrackResult, frame: Frame, dt: float) -> ControlOutput:
        """The hold law on the desired features moved by the followed axes (modes/follow.py)."""
        host = self.host
        s_star = self.follow.desired(res.xy_desired_norm, host.core.q_cmd, dt,
                                     (int(res.locks), int(res.relocks)))
        return host.core.step(res.xy_norm, s_star, frame.t_capture_s, host.clock.now(), dt)

    def _attitude_step(self, frame: Frame, dt: float) -> ControlOutput:
        """A commanded attitude: the planned move (open loop in joint space: the attitude is
        relative to the base), then the view reached is held (relock, HOLD)."""
        mv = self.attitude
        t = frame.t_capture_s - self.cfg.control.feedforward.camera_latency_s
        out = self.host.core.adopt(mv.step(t, dt))
        if mv.done:
            self.moving = False
            self._relock_or_idle(frame.t_capture_s, "attitude reached")
            self.follow.reset(self.host.core.q_cmd)
            self._event("attitude_done", f"{mv.planned_time_s:.3f} s planned")
        return out

    def _end_move(self, why: str) -> None:
        """Stop an attitude move where it is (the core takes the setpoint)."""
        if self.moving:
            self.attitude.cancel()
            self.moving = False
            self.host.core.reset(np.array(self.attitude.q_cmd, float), self.host.clock.now())
            self._event("attitude_stopped", why)

    def _dct_wanted(self, state: State) -> bool:
        """DCT servoing should start: on request (hold, goto_view) or in a servoing state."""
        return self.dct_pending or state in (State.ACQUIRE, State.RECOVER, State.HOLD)

    def _dct_step(self, frame: Frame, dt: float) -> ControlOutput:
        """DCT mode: enter from IDLE-on-request/ACQUIRE/RECOVER (no tracker lock needed)."""
        host = self.host
        ctl: DctController = self.controller("dct")
        if not self.dct_active:
            ref = self._view_reference
            if ref is None:
                ref = self.dct_reference if self.dct_reference is not None else frame.image
            self._view_reference = None
            ctl.set_reference(ref)
            ctl.reset(host.core.q_cmd, frame.t_capture_s)
            self._carry_in(ctl, frame.t_capture_s - host.core.camera_latency_s)
            self.dct_active, self.dct_pending = True, False
            self._event("dct_start")
            host.set_state(State.HOLD, "DCT servoing")
            return host.core.hold()
        if host.state is not State.HOLD:
            host.set_state(State.HOLD, "DCT servoing")
        timing = self._timing(frame)
        out = self.host.core.adopt(ctl.step(frame.image, timing.t_exp_s, dt, timing))
        return out

    def _slew_step(self, res: TrackResult, frame: Frame, dt: float) -> ControlOutput:
        host = self.host
        ctl: SlewController = self.controller("slew")
        timing = self._timing(frame)
        if self._slew_carry:
            self._slew_carry = False
            self._carry_in(ctl, timing.t_exp_s)
        out = self.host.core.adopt(ctl.step(res, timing.t_exp_s, dt, frame.image, timing))
        if ctl.relock_requested and ctl.phase != "track":
            try:
                host.tracker.relock() if host.tracker.locked else host.tracker.lock()
            except LockError as exc:
                log.debug("slew relock: %s", exc)
        if ctl.done:
            self.slewing = False
            self._end_slew(ctl, timing, f"slew to {ctl.view.name!r} done"
                           + ("" if ctl.converged else f" ({ctl.reason})"))
            self._event("slew_done", ctl.reason)
        elif ctl.failed:
            self.slewing = False
            self.reason = ctl.reason
            self._relock_or_idle(frame.t_capture_s, f"slew failed: {ctl.reason}")
            self._event("slew_failed", ctl.reason)
        return out

    def _end_slew(self, ctl: SlewController, timing: LoopTiming, why: str) -> None:
        """A slew is done: the hold law holds the view the slew planned to reach (the tracker's
        reference moved onto it, :meth:`FeatureTracker.relock_to`), carrying on the slew's
        disturbance estimate, so a moving base stays cancelled across the handover. Without
        a usable reference: a fresh one where the camera is (or IDLE)."""
        host = self.host
        G = ctl.goal_homography()
        if G is not None and host.tracker.locked:
            try:
                host.tracker.relock_to(G)
            except LockError as exc:
                log.debug("slew end: %s", exc)
            else:
                # the law's q* (to the planned end) is the follower's d + its plan offset
                self._hand_back(ctl, timing.t_exp_s, offset=ctl.follower.p)
                host.count_lock()
                host.set_state(State.HOLD, why)
                return
        self._relock_or_idle(timing.t_exp_s, why)

    def _relock_or_idle(self, t: float, why: str) -> None:
        """End of a slew: hold the view reached (a fresh tracker reference) or, without
        enough features, hold the setpoint in IDLE."""
        host = self.host
        host.core.reset(host.core.q_cmd, t)
        try:
            host.tracker.relock() if host.tracker.locked else host.tracker.lock()
        except LockError as exc:
            host.set_state(State.IDLE, f"{why}; cannot lock: {exc}")
            return
        host.count_lock()
        host.set_state(State.HOLD, why)

    # ------------------------------------------------------------------ state machine hooks

    def locked(self, res: Optional[TrackResult]) -> str:
        """The tracker was just locked (ACQUIRE, or a hold command): centre mode takes its
        target; follow mode follows from here. Returns a note for the operator ('' when there
        is nothing to say)."""
        if self.mode == "follow":
            self.follow.reset(self.host.core.q_cmd)
        if self.mode != "centre" or self.selector.acquired:
            return ""
        try:
            self.acquire_target(res)
        except TargetError as exc:
            log.debug("centre target: %s", exc)
            return f"no centre target ({exc})"
        return ""

    def fault(self, reason: str) -> None:
        """The controller enters FAULT: a timed slew plan cannot survive the gap; the setpoint
        goes back to the core where the slew left it."""
        self._end_move(f"fault: {reason}")
        if not self.slewing:
            return
        ctl = self.controller("slew")
        ctl.cancel(f"fault: {reason}")
        self.reason = ctl.reason
        self.slewing = False
        self.host.core.reset(np.array(ctl.q_cmd, float), self.host.clock.now())
        self._event("slew_failed", ctl.reason)

    def resume(self) -> None:
        """Back from FAULT: the active mode continues from the setpoint the link re-armed
        with (its target / DCT reference are kept)."""
        t = self.host.clock.now()
        if self.dct_active:
            self.controller("dct").reset(self.host.core.q_cmd, t)
        if self.centring:
            self.controller("centre").reset(self.host.core.q_cmd, t)

    def hold_requested(self) -> Optional[CommandResult]:
        """The operator asked to hold: in DCT mode that starts DCT servoing on the next
        frame (the result); None: the state machine's hold applies."""
        if self.mode != "dct":
            return None
        if self.dct_active:
            return CommandResult(True, "already servoing (DCT)")
        self.dct_pending = True
        return CommandResult(True, "DCT: the next frame is the reference")

    def stop(self, why: str) -> None:
        """Release, re-acquire or home: whatever mode drives hands the setpoint back to the
        core, where it is."""
        core, t = self.host.core, self.host.clock.now()
        self._end_move(why)
        if self.slewing:
            self.controller("slew").cancel(why)
            self.slewing = False
        if self.dct_active or self.dct_pending:
            core.reset(self.controller("dct").q_cmd, t)
            self.dct_active = self.dct_pending = False
            self._view_reference = None
        if self.centring:
            core.reset(self.controller("centre").q_cmd, t)
            self.selector.release()

    # ------------------------------------------------------------------ commands

    def acquire_target(self, res: Optional[TrackResult], rect=None) -> str:
        """Make the features in ``rect`` (capture px; None: the cluster) the centre target."""
        if res is None or res.n == 0:
            raise TargetError("no tracked features yet")
        self.selector.acquire(res, rect, self.host.last_image)
        ctl: CentreController = self.controller("centre")
        ctl.reset(self.host.core.q_cmd, self.host.clock.now())
        ctl.q_rate = np.array(self.host.core.q_rate, float)
        self._centre_carry = True         # the first centre frame carries on the hold law's estimate
        self._event("target", "cluster" if rect is None else str(tuple(round(v, 1) for v in rect)))
        return f"target: {self.selector.n_points} features"

    def _leave(self, t: float) -> None:
        """Hand the setpoint back to the hold law (continuous)."""
        host = self.host
        ctl = self.controller()
        if ctl is not None:
            # the servos may be moving (a base in motion): keep the servo estimate and the rate
            self._hand_back(ctl, t)
        if self.slewing:
            self.controller("slew").cancel("mode changed")
        self._end_move("mode changed")
        # (follow: the desired view has turned away from the tracker's reference)
        if self.mode in ("dct", "centre", "follow") and host.tracker.locked:
            try:              # the hold law holds the view reached, not an old reference
                host.tracker.relock()
            except LockError:
                host.tracker.unlock()
        self.slewing = self.dct_active = self.dct_pending = False
        self._view_reference = None
        self.selector.release()

    def set_mode(self, mode: str, last_result: Optional[TrackResult] = None) -> str:
        """Switch to ``mode``; ``last_result``: the latest tracking (centre takes its target
        from it). Returns the operator's message; ValueError for an unknown mode."""
        if mode not in MODES:
            raise ValueError(f"mode: expected one of {', '.join(MODES)}, got {mode!r}")
        if mode == self.mode and not self.slewing:
            return f"mode {mode}"
        host = self.host
        t = host.clock.now()
        self._leave(t)
        self.mode = mode
        self.reason = ""
        ctl = self.controller()
        if ctl is not None:
            ctl.reset(host.core.q_cmd, t)
        self._event("mode", mode)
        msg = f"mode {mode}"
        if mode == "follow":
            self.follow.reset(host.core.q_cmd)
            msg += f" ({self.follow.describe()})"
        if mode == "dct":
            if host.state in (State.IDLE, State.ACQUIRE, State.HOLD, State.RECOVER):
                self.dct_pending = True
        elif mode == "centre" and host.state is State.HOLD:
            try:
                msg += "; " + self.acquire_target(last_result)
            except TargetError as exc:
                msg += f"; no target yet ({exc})"
        if mode != "dct" and host.state is State.HOLD and not host.tracker.locked:
            host.set_state(State.ACQUIRE, msg)     # leaving DCT: the hold law needs a lock
        return msg

    def refresh_views(self) -> None:
        try:
            self.view_names = tuple(self.views.names())
        except ViewError as exc:
            log.warning("%s", exc)
            self.view_names = ()

    def save_view(self, name: str):
        image = self.host.last_image
        if image is None:
            raise ViewError("no frame yet")
        view = make_view(name, self.host.core.q_cmd, image, self.camera, self.cfg.modes.views)
        path = self.views.save(view)
        self.refresh_views()
        self._event("save_view", name)
        return path

    def goto_view(self, name: str) -> str:
        """Go to a saved view: in DCT mode by a joint move to where it was saved and DCT
        servoing to its image (for scenes without corners, where the slew's ORB match
        fails); in any other mode by the slew mode's planned geodesic."""
        view = self.views.load(name)          # ViewError: one line
        if self.mode == "dct":
            self._view_reference = view.image
            self.dct_active, self.dct_pending = False, True
            self.host.move_joints(view.q_rad)
            self._event("goto_view", name)
            return f"DCT to {name!r}: pointing the joints, then servoing to its image"
        if self.mode != "slew":
            self.set_mode("slew")
        ctl: SlewController = self.controller("slew")
        core = self.host.core
        t = self.host.clock.now() - core.camera_latency_s
        ctl.start(view, core.q_cmd, t, core.q_rate)
        self._slew_carry = True           # the first slew frame carries on the hold law's estimate
        self.slewing = True
        self.reason = ""
        self._event("goto_view", name)
        return f"slewing to {name!r}"

    # The operator's mode and view commands (the controller's cmd_* handlers delegate here);
    # errors come back as refused results naming the command.

    def cmd_set_mode(self, args: dict, last_result: Optional[TrackResult]) -> CommandResult:
        return CommandResult(True, self.set_mode(args["mode"], last_result))

    def cmd_save_view(self, args: dict) -> CommandResult:
        try:
            path = self.save_view(args["name"])
        except ViewError as exc:
            return CommandResult(False, f"save_view: {exc}")
        return CommandResult(True, f"view {args['name']!r} saved to {path}",
                             {"views": list(self.view_names)})

    def cmd_goto_view(self, args: dict) -> CommandResult:
        try:
            return CommandResult(True, self.goto_view(args["name"]))
        except ViewError as exc:
            return CommandResult(False, f"goto_view: {exc}")

    def cmd_list_views(self, args: dict) -> CommandResult:
        self.refresh_views()
        names = list(self.view_names)
        return CommandResult(True, f"{len(names)} views" + (": " + ", ".join(names) if names else ""),
                             {"views": names})

    def _follow_from_here(self) -> None:
        """Follow from the current joints and view: the tracker takes the view reached as its
        reference first (else the desired features would jump back to the old reference)."""
        host = self.host
        if host.tracker.locked:
            try:
                host.tracker.relock()
            except LockError:
                pass
        self.follow.reset(host.core.q_cmd)

    def cmd_set_follow(self, args: dict) -> CommandResult:
        """Per-axis hold/follow; the mode becomes follow (any axis follows) or hold."""
        was_following = self.mode == "follow"
        self.follow.set_axes(args)
        mode = "follow" if self.follow.following else "hold"
        msg = self.set_mode(mode, None) if mode != self.mode else f"mode {mode}"
        if mode == "follow" and was_following:
            self._follow_from_here()
        return CommandResult(True, f"{msg}: {self.follow.describe()}")

    def cmd_set_attitude(self, args: dict) -> CommandResult:
        """A planned move to a camera attitude relative to the base (already checked against
        the joint range by the command table), or a rate move; afterwards hold (or follow,
        per ``follow``) the view reached."""
        host = self.host
        if "follow" in args:
            self.follow.set_axes(args["follow"])
            base = "follow" if self.follow.following else "hold"
        else:                     # hold or follow stay; any other mode gives way to hold
            base = self.mode if self.mode in ("hold", "follow") else "hold"
        if self.mode != base:
            self.set_mode(base, None)
        self._end_move("new attitude command")
        t = host.clock.now() - self.cfg.control.feedforward.camera_latency_s
        self.reason = ""
        if "rates_deg_s" in args:
            rates = np.radians(args["rates_deg_s"])
            if not rates.any():
                self._relock_or_idle(host.clock.now(), "attitude rates stopped")
                return CommandResult(True, "rates zero: holding here")
            self.attitude.start_rates(rates, host.core.q_cmd, t)
            self.moving = True
            self._event("attitude_rates", str(tuple(args["rates_deg_s"])))
            return CommandResult(True, "attitude rates (yaw, pitch, roll) %g, %g, %g deg/s"
                                 % tuple(args["rates_deg_s"]))
        yaw, pitch, roll = args["attitude_deg"]
        R = euler_to_matrix(*np.radians([yaw, pitch, roll]))
        planned = self.attitude.start(R, host.core.q_cmd, t)
        self.moving = True
        self._event("attitude", f"{yaw:g}, {pitch:g}, {roll:g}")
        after = self.follow.describe() if base == "follow" else "hold"
        return CommandResult(True, f"to yaw {yaw:g}, pitch {pitch:g}, roll {roll:g} deg: "
                                   f"{planned:.2f} s planned, then {after}",
                             {"planned_time_s": planned})

    def cmd_delete_view(self, args: dict) -> CommandResult:
        try:
            self.views.delete(args["name"])
        except ViewError as exc:
            return CommandResult(False, f"delete_view: {exc}")
        self.refresh_views()
        return CommandResult(True, f"view {args['name']!r} deleted",
                             {"views": list(self.view_names)})

    # ------------------------------------------------------------------ telemetry

    def telemetry(self, now: float, capture_size: tuple[int, int],
                  to_processing: Callable[[np.ndarray], np.ndarray]) -> dict:
        """The mode's fields of a Telemetry snapshot (``to_processing``: capture px ->
        processing px, for the target box the UI draws)."""
        d: dict[str, Any] = dict(mode=self.mode, mode_reason=self.reason,
                                 capture_size=capture_size, views=self.view_names)
        ctl = self._ctls.get(self.mode)
        if self.moving:
            mv = self.attitude
            d["mode_phase"] = f"attitude {mv.phase}"
            if mv.phase == "move" and mv.plan is not None:
                t = now - self.cfg.control.feedforward.camera_latency_s
                d["slew_planned_s"] = mv.planned_time_s
                d["slew_progress"] = float(mv.plan.progress(t)[0])
            return d
        if self.mode == "follow":
            d["mode_phase"] = self.follow.describe()
        if self.mode == "centre" and ctl is not None:
            d["mode_phase"] = ctl.phase if self.selector.acquired else "no target"
            box = self.selector.region_px()
            if box is not None:
                a = to_processing(np.array([box[:2], box[2:]], float))
                d["target_box"] = tuple(float(v) for v in a.reshape(-1))
        elif self.mode == "slew" and ctl is not None:
            d["mode_phase"] = ctl.phase
            d["mode_reason"] = ctl.reason or self.reason
            d["slew_planned_s"] = ctl.planned_time_s if ctl.planned_time_s > 0 else math.nan
            t = now - self.host.core.camera_latency_s
            if ctl.phase == "done":
                d["slew_progress"] = 1.0
            elif ctl.active and ctl.planned_time_s > 0:
                # the fraction of the planned time gone (the plan runs in the world frame)
                d["slew_progress"] = min(1.0, max(0.0, (t - ctl.t_start_s) / ctl.planned_time_s))
        elif self.mode == "dct" and ctl is not None:
            d["mode_phase"] = ctl.phase if self.dct_active \
                else ("waiting for a frame" if self.dct_pending else "idle")
            if self.dct_active and ctl.phase == "lost":
                d["mode_reason"] = ctl.reason
            d["dct_iterations"] = int(ctl.iterations)
            d["dct_converged"] = bool(ctl.converged)
        return d
