"""Telemetry snapshots and operator commands: the contract between the controller and its UIs.

The control loop publishes an immutable :class:`Telemetry` snapshot per frame (cheap: small
arrays, references only); consumers (control socket, in-process UI) read the latest snapshot
at their own rate and never hold the loop up. Commands flow the other way as
:class:`Command` values, validated before they reach the controller.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


class State(str, enum.Enum):
    """Controller states (docs/control.md, "When the law acts: the controller's states")."""

    IDLE = "IDLE"          # not locked; servos hold
    ACQUIRE = "ACQUIRE"    # waiting for enough corners in the centre region
    HOLD = "HOLD"          # locked: servoing to keep the view
    RECOVER = "RECOVER"    # too few features: hold the last setpoint, replenish, re-lock
    HOME = "HOME"          # moving to the home pose
    FAULT = "FAULT"        # camera or serial lost: not streaming, retrying


@dataclass(frozen=True)
class LinkStatus:
    """Serial link as seen by the controller."""

    connected: bool = False
    port: str = ""
    firmware_version: str = ""        # "major.minor.patch", "" until the handshake
    enabled: bool = False             # servo pulses on
    failsafe: bool = False            # firmware failsafe latched
    frames_sent: int = 0
    naks: int = 0
    crc_errors: int = 0               # reported by the firmware (host -> firmware direction)
    rtt_ms: float = math.nan          # last PING round trip
    error: str = ""                   # last link error, one line


@dataclass(frozen=True)
class Telemetry:
    """One snapshot of the controller, published once per processed frame.

    Angles in degrees for display (the control law itself works in radians).
    Pixel coordinates are in the processing image (``image_size``), origin top-left.
    """

    t_s: float = 0.0                                  # controller clock (monotonic or virtual)
    frame_index: int = -1
    state: State = State.IDLE
    loop_hz: float = 0.0                              # processed frames per second (smoothed)
    latency_ms: float = math.nan                      # capture -> serial write, this frame
    latency_p95_ms: float = math.nan                  # over the last ~2 s
    stage_ms: dict[str, float] = field(default_factory=dict)  # per-stage time, this frame
    n_features: int = 0
    error_px: float = math.nan                        # RMS feature error |s - s*| in pixels
    error_deg: float = math.nan                       # pointing error estimate from the homography
    q_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)           # commanded joint angles
    q_dot_deg_s: tuple[float, float, float] = (0.0, 0.0, 0.0)     # commanded joint rates
    joint_lower_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    joint_upper_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    at_limit: tuple[bool, bool, bool] = (False, False, False)
    gains: tuple[float, float, float] = (0.0, 0.0, 0.0)           # lambda0, lambda_inf, slope
    law: str = "proportional"
    law_params: dict[str, Any] = field(default_factory=dict)      # the active law's tunables:
    #   its config section's keys and values (control.gain / control.feedforward / control.pid)
    link: LinkStatus = field(default_factory=LinkStatus)
    image_size: tuple[int, int] = (0, 0)              # (width, height) of the processing image
    points_px: np.ndarray | None = None               # (N, 2) float32 tracked features
    desired_px: np.ndarray | None = None              # (N, 2) float32 their desired positions
    preview: np.ndarray | None = None                 # small uint8 grey image (e.g. 80x60), or None
    message: str = ""                                 # last notable event, one line
    # event-loop health: lateness of a 10 ms timer over the last 5 s (wall time of the loop,
    # also on the simulator's virtual clock; docs/performance.md)
    loop_stall_max_ms: float = math.nan
    loop_stall_p99_ms: float = math.nan
    # control modes (docs/modes.md)
    mode: str = "hold"                                # hold | centre | slew | dct | follow
    mode_phase: str = ""                              # centre: tracking/lost/search; slew:
    #                                                   point/match/track/done/failed; dct: servo/converged/lost
    mode_reason: str = ""                             # slew failure / DCT lost reason, one line
    target_box: tuple[float, float, float, float] | None = None   # centre target, processing px
    capture_size: tuple[int, int] = (0, 0)            # (width, height) of the capture frames
    views: tuple[str, ...] = ()                       # saved view names
    slew_progress: float = math.nan                   # 0..1 along the planned slew
    slew_planned_s: float = math.nan                  # planned slew duration
    dct_iterations: int = 0
    dct_converged: bool = False
    # the law's online estimate of the loop timing (docs/control.md) and how it compares with
    # the plant file (docs/identify.md); NaN / False / 0 for a law that does not estimate it
    est_camera_latency_ms: float = math.nan
    est_servo_lag_ms: float = math.nan               # equivalent lag (2 zeta / wn: second order)
    est_servo_natural_hz: float = math.nan           # NaN: the first-order model
    est_converged: bool = False                      # the last evaluation confirmed the estimate
    est_updates: int = 0                             # times the estimate moved
    plant_drift: str = ""                            # one line while off the plant file, else ""
    # the feed-forward guard (docs/control.md, "Robustness"): the prediction level it runs
    # ('full', 'rate', 'none', 'proportional'; "" for another law) and its changes so far
    law_level: str = ""
    guard_events: int = 0

    def to_json(self, *, with_points: bool = True, with_preview: bool = False) -> dict[str, Any]:
        """JSON-able dict (arrays as nested lists, rounded to keep socket lines short)."""
        out: dict[str, Any] = {
            "t_s": round(self.t_s, 4), "frame_index": self.frame_index, "state": self.state.value,
            "loop_hz": _r(self.loop_hz, 2), "latency_ms": _r(self.latency_ms, 3),
            "latency_p95_ms": _r(self.latency_p95_ms, 3),
            "stage_ms": {k: _r(v, 3) for k, v in self.stage_ms.items()},
            "n_features": self.n_features, "error_px": _r(self.error_px, 3),
            "error_deg": _r(self.error_deg, 4),
            "q_deg": [_r(x, 3) for x in self.q_deg], "q_dot_deg_s": [_r(x, 3) for x in self.q_dot_deg_s],
            "joint_lower_deg": list(self.joint_lower_deg), "joint_upper_deg": list(self.joint_upper_deg),
            "at_limit": list(self.at_limit), "gains": list(self.gains), "law": self.law,
            "law_params": dict(self.law_params),
            "link": {k: (_r(v, 3) if isinstance(v, float) else v) for k, v in vars(self.link).items()},
            "image_size": list(self.image_size), "message": self.message,
            "mode": self.mode, "mode_phase": self.mode_phase, "mode_reason": self.mode_reason,
            "target_box": None if self.target_box is None else [_r(v, 1) for v in self.target_box],
            "capture_size": list(self.capture_size), "views": list(self.views),
            "slew_progress": _r(self.slew_progress, 3), "slew_planned_s": _r(self.slew_planned_s, 3),
            "dct_iterations": self.dct_iterations, "dct_converged": self.dct_converged,
            "loop_stall_max_ms": _r(self.loop_stall_max_ms, 3),
            "loop_stall_p99_ms": _r(self.loop_stall_p99_ms, 3),
            "est_camera_latency_ms": _r(self.est_camera_latency_ms, 3),
            "est_servo_lag_ms": _r(self.est_servo_lag_ms, 3),
            "est_servo_natural_hz": _r(self.est_servo_natural_hz, 3),
            "est_converged": self.est_converged, "est_updates": self.est_updates,
            "plant_drift": self.plant_drift,
            "law_level": self.law_level, "guard_events": self.guard_events,
        }
        if with_points:
            out["points_px"] = _pts(self.points_px)
            out["desired_px"] = _pts(self.desired_px)
        if with_preview and self.preview is not None:
            out["preview"] = {"width": int(self.preview.shape[1]), "height": int(self.preview.shape[0]),
                              "data": self.preview.astype(np.uint8).tobytes().hex()}
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "Telemetry":
        """Inverse of :meth:`to_json` (for the out-of-process UI). Raises KeyError/ValueError."""
        preview = None
        if d.get("preview"):
            p = d["preview"]
            preview = np.frombuffer(bytes.fromhex(p["data"]), np.uint8).reshape(p["height"], p["width"])
        nan = math.nan
        return cls(
            t_s=float(d["t_s"]), frame_index=int(d["frame_index"]), state=State(d["state"]),
            loop_hz=float(d["loop_hz"] if d["loop_hz"] is not None else nan),
            latency_ms=_f(d.get("latency_ms")), latency_p95_ms=_f(d.get("latency_p95_ms")),
            stage_ms={k: _f(v) for k, v in d.get("stage_ms", {}).items()},
            n_features=int(d["n_features"]), error_px=_f(d.get("error_px")),
            error_deg=_f(d.get("error_deg")), q_deg=tuple(map(float, d["q_deg"])),
            q_dot_deg_s=tuple(map(float, d["q_dot_deg_s"])),
            joint_lower_deg=tuple(map(float, d["joint_lower_deg"])),
            joint_upper_deg=tuple(map(float, d["joint_upper_deg"])),
            at_limit=tuple(map(bool, d["at_limit"])), gains=tuple(map(float, d["gains"])),
            law=str(d.get("law", "")),
            law_params={str(k): v for k, v in (d.get("law_params") or {}).items()},
            link=LinkStatus(**{k: (_f(v) if k == "rtt_ms" else v) for k, v in d["link"].items()}),
            image_size=tuple(d["image_size"]),
            points_px=_arr(d.get("points_px")), desired_px=_arr(d.get("desired_px")),
            preview=preview, message=str(d.get("message", "")),
            mode=str(d.get("mode", "hold")), mode_phase=str(d.get("mode_phase", "")),
            mode_reason=str(d.get("mode_reason", "")),
            target_box=tuple(map(float, d["target_box"])) if d.get("target_box") else None,
            capture_size=tuple(d.get("capture_size", (0, 0))),
            views=tuple(map(str, d.get("views", ()))),
            slew_progress=_f(d.get("slew_progress")), slew_planned_s=_f(d.get("slew_planned_s")),
            dct_iterations=int(d.get("dct_iterations", 0)),
            dct_converged=bool(d.get("dct_converged", False)),
            loop_stall_max_ms=_f(d.get("loop_stall_max_ms")),
            loop_stall_p99_ms=_f(d.get("loop_stall_p99_ms")),
            est_camera_latency_ms=_f(d.get("est_camera_latency_ms")),
            est_servo_lag_ms=_f(d.get("est_servo_lag_ms")),
            est_servo_natural_hz=_f(d.get("est_servo_natural_hz")),
            est_converged=bool(d.get("est_converged", False)),
            est_updates=int(d.get("est_updates", 0)),
            law_level=str(d.get("law_level", "")),
            guard_events=int(d.get("guard_events", 0)),
            plant_drift=str(d.get("plant_drift", "")),
        )


def _r(x: float, nd: int) -> float | None:
    """Round for JSON; NaN/inf become null (JSON has no NaN)."""
    return round(float(x), nd) if math.isfinite(x) else None


def _f(x: Any) -> float:
    return math.nan if x is None else float(x)


def _pts(a: np.ndarray | None) -> list | None:
    return None if a is None else np.round(np.asarray(a, float), 2).tolist()


def _arr(v: Any) -> np.ndarray | None:
    return None if v is None else np.asarray(v, np.float32).reshape(-1, 2)


class CommandKind(str, enum.Enum):
    HOLD = "hold"              # lock on the current view now
    RELEASE = "release"        # stop servoing (servos hold their position)
    REACQUIRE = "reacquire"    # drop the lock and detect afresh
    HOME = "home"              # go to the home pose
    ENABLE = "enable"          # servo pulses on
    DISABLE = "disable"        # servo pulses off (limp)
    CLEAR_FAILSAFE = "clear_failsafe"  # leave a latched firmware failsafe (then enable)
    SET_GAINS = "set_gains"    # args: lambda0, lambda_inf, slope (1/s)
    SET_FEEDFORWARD = "set_feedforward"  # args: any of control.feedforward's keys (live)
    SET_PID = "set_pid"        # args: any of control.pid's keys kp, ki, kd (live)
    JOG = "jog"                # args: joint (0..2), delta_deg: a manual, speed-limited move
    SAVE_VIEW = "save_view"    # args: name (saved views, modes.views.directory)
    GOTO_VIEW = "goto_view"    # args: name: slew to a saved view (switches to the slew mode;
    #                            in the dct mode: a joint move, then DCT to the view's image)
    LIST_VIEWS = "list_views"  # result data: {"views": [names]}
    DELETE_VIEW = "delete_view"  # args: name
    SET_MODE = "set_mode"      # args: mode (hold | centre | slew | dct)
    SELECT_TARGET = "select_target"  # args: rect_px [x0, y0, x1, y1] capture px (optional)
    SET_ATTITUDE = "set_attitude"  # args: yaw_deg, pitch_deg[, roll_deg] (camera relative to the
    #                            base, docs/mavlink.md) or *_rate_deg_s; [follow]: per-axis hold/follow
    SET_FOLLOW = "set_follow"  # args: yaw/pitch/roll: hold | follow (the follow mode, docs/modes.md)
    STOP = "stop"              # shut the controller down cleanly


@dataclass(frozen=True)
class Command:
    kind: CommandKind
    args: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class CommandResult:
    ok: bool
    message: str = ""
    data: dict[str, Any] | None = None     # command-specific result (list_views: views)


class ControllerHandle(Protocol):
    """What the socket server and the UI need of a controller (real or fake)."""

    def snapshot(self) -> Telemetry:
        """The latest telemetry; never blocks."""
        ...

    async def command(self, cmd: Command) -> CommandResult:
        """Apply an operator command; validation errors come back as ok=False with a message."""
        ...
