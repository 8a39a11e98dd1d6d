"""The operator commands: one table (name -> handler, argument schema, states that allow it).

Every operator command -- from the control socket, the UI, the simulator's scripts -- is a
:class:`~gimbal_vbac.telemetry.Command`; :data:`COMMANDS` says, for each kind, how its
arguments are checked (:meth:`CommandSpec.validate`, pure: raises :class:`RequestError`
naming the field) and in which controller states it is accepted. The controller runs the
handler ``cmd_<kind>`` of the kind (:meth:`gimbal_vbac.service.controller.Controller._apply`),
as Klipper registers its ``cmd_X`` handlers in one place.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from .. import config as _config
from ..config import FeedForwardConfig, GainConfig, PidConfig
from ..telemetry import CommandKind, State
from ..vocabulary import FOLLOW_AXES, GAIN_KEYS, MODES

__all__ = ["RequestError", "CommandSpec", "COMMANDS", "validate_command", "validate_gains",
           "VIEW_NAME_RE", "quote_list", "describe", "unknown_key", "reject_unknown_keys",
           "is_number"]

# matched with fullmatch: "$" alone would also accept a name ending in a newline
VIEW_NAME_RE = re.compile(r"[A-Za-z0-9_.-]{1,32}")
# rect_px coordinates: capture pixels; a generous bound (any real capture size is far below)
RECT_PX_MAX = 100_000


class RequestError(Exception):
    """A request that fails validation; ``field`` names the offending key (None: whole line)."""

    def __init__(self, field: str | None, message: str, req_id: Any = None):
        self.field = field
        self.message = message
        self.req_id = req_id
        super().__init__(f"{field}: {message}" if field else message)


def quote_list(names) -> str:
    return ", ".join(f"'{n}'" for n in names)


# Longest value quoted back in an error message (a client may send a 64 KiB string).
DESCRIBE_MAX_CHARS = 60


def describe(value: Any) -> str:
    """A value as an error message quotes it: one line, at most ~60 characters."""
    if value is None:
        return "null"
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    text = json.dumps(value) if isinstance(value, str) else repr(value)
    if len(text) > DESCRIBE_MAX_CHARS:
        text = f"{text[:DESCRIBE_MAX_CHARS - 20]}... ({len(text)} characters)"
    return text


def unknown_key(key: str, allowed, where: str = "") -> RequestError:
    close = difflib.get_close_matches(str(key)[:64], allowed, n=1, cutoff=0.6)
    if len(str(key)) > 64:
        key = describe(str(key))
    hint = f"; did you mean '{close[0]}'?" if close else f"; valid keys: {', '.join(allowed)}"
    return RequestError(f"{where}{key}", f"unknown key{hint}")


def reject_unknown_keys(args: dict, allowed, where: str = "args.") -> None:
    """Raise for the first key of ``args`` not in ``allowed`` (with a "did you mean")."""
    for k in args:
        if k not in allowed:
            raise unknown_key(k, tuple(allowed), where)


def is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def validate_gains(args: Any, field_prefix: str = "args",
                   cfg: _config.Config | None = None) -> GainConfig:
    """Check set_gains arguments against the config schema (types, ranges, lambda_inf <=
    lambda0, lambda0 <= 0.25 * camera.fps of ``cfg``, the running config; default: the
    defaults, 45 Hz).

    All three gains are required (a command states the whole gain, as the config file does).
    Raises RequestError naming the first bad field, with the schema's own message.
    """
    if not isinstance(args, dict):
        raise RequestError(field_prefix, f"expected an object with {quote_list(GAIN_KEYS)}, "
                                          f"got {describe(args)}")
    reject_unknown_keys(args, GAIN_KEYS, f"{field_prefix}.")
    for k in GAIN_KEYS:
        if k not in args:
            raise RequestError(f"{field_prefix}.{k}", "missing required key")
    # The config loader does the type and range checks from the GainConfig declarations, so the
    # socket, the settings screen and the config file all say exactly the same thing.
    source = "set_gains"
    loader = _config._Loader(source, Path.cwd())
    gains = loader.dataclass_value(GainConfig, dict(args), field_prefix)
    if loader.errors:
        field, _, message = loader.errors[0][len(source) + 2:].partition(": ")
        raise RequestError(field, message)
    base = cfg if cfg is not None else _config.Config(
        calibration=_config.CalibrationConfig(file=""))
    candidate = dataclasses.replace(base, control=dataclasses.replace(base.control, gain=gains))
    for path, message in _config._cross_checks(candidate):
        if path.startswith("control.gain."):
            raise RequestError(f"{field_prefix}.{path[len('control.gain.'):]}", message)
    return gains


# ---- argument schemas: each takes the raw ``args`` object (already a dict) and the running
# config (None: the defaults), for the limits that depend on it (the gain bound on camera.fps)

Schema = Callable[[dict, "_config.Config | None"], dict]


def _no_args(kind: CommandKind) -> Schema:
    def check(args: dict, cfg=None) -> dict:
        for k in args:
            raise RequestError(f"args.{k}", f"unknown argument; '{kind.value}' takes none")
        return {}
    return check


def _gains_args(args: dict, cfg=None) -> dict:
    g = validate_gains(args, cfg=cfg)
    return {k: getattr(g, k) for k in GAIN_KEYS}


def _view_name_args(args: dict, cfg=None) -> dict:
    reject_unknown_keys(args, ("name",))
    name = args.get("name")
    if name is None:
        raise RequestError("args.name", "missing required key")
    if not isinstance(name, str) or not VIEW_NAME_RE.fullmatch(name) or name[0] in ".-":
        raise RequestError("args.name", f"expected 1 to 32 characters of A-Z a-z 0-9 _ . -, "
                                        f"starting with a letter, digit or _, "
                                        f"got {describe(name)}")
    return {"name": name}


def _mode_args(args: dict, cfg=None) -> dict:
    reject_unknown_keys(args, ("mode",))
    if "mode" not in args:
        raise RequestError("args.mode", f"missing required key (one of {quote_list(MODES)})")
    mode = args["mode"]
    if not isinstance(mode, str) or mode not in MODES:
        close = difflib.get_close_matches(str(mode), MODES, n=1, cutoff=0.5)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise RequestError("args.mode", f"expected one of {quote_list(MODES)}, "
                                        f"got {describe(mode)}{hint}")
    return {"mode": mode}


def _target_args(args: dict, cfg=None) -> dict:
    reject_unknown_keys(args, ("rect_px",))
    rect = args.get("rect_px")
    if rect is None:
        return {}                                   # the whole feature cluster
    if not isinstance(rect, (list, tuple)) or len(rect) != 4:
        raise RequestError("args.rect_px", f"expected [x0, y0, x1, y1] (capture pixels), "
                                           f"got {describe(rect)}")
    for i, v in enumerate(rect):
        if not is_number(v) or not math.isfinite(v) or not -RECT_PX_MAX <= v <= RECT_PX_MAX:
            raise RequestError(f"args.rect_px[{i}]", f"expected a finite number of pixels, "
                                                     f"got {describe(v)}")
    x0, y0, x1, y1 = (float(v) for v in rect)
    if not x1 > x0:
        raise RequestError("args.rect_px", f"expected x0 < x1, got x0 = {x0:g}, x1 = {x1:g}")
    if not y1 > y0:
        raise RequestError("args.rect_px", f"expected y0 < y1, got y0 = {y0:g}, y1 = {y1:g}")
    return {"rect_px": (x0, y0, x1, y1)}


_ANGLE_KEYS = ("yaw_deg", "pitch_deg", "roll_deg")
_RATE_KEYS = ("yaw_rate_deg_s", "pitch_rate_deg_s", "roll_rate_deg_s")
_FOLLOW_KEYS = ("yaw", "pitch", "roll")
# Largest commanded attitude rate (a bound on bad input; the servos reach 600 deg/s).
ATTITUDE_RATE_MAX_DEG_S = 360.0


def _follow_settings(value: Any, field: str) -> dict:
    if not isinstance(value, dict) or not value:
        raise RequestError(field, f"expected an object with some of {quote_list(_FOLLOW_KEYS)}, "
                                  f"got {describe(value)}")
    reject_unknown_keys(value, _FOLLOW_KEYS, f"{field}.")
    for k, v in value.items():
        if v not in FOLLOW_AXES:
            raise RequestError(f"{field}.{k}", f"expected one of {quote_list(FOLLOW_AXES)}, "
                                               f"got {describe(v)}")
    return dict(value)


def _follow_args(args: dict, cfg=None) -> dict:
    if not args:
        raise RequestError("args", f"expected some of {quote_list(_FOLLOW_KEYS)}")
    return _follow_settings(args, "args")


def _number(args: dict, key: str, lo: float, hi: float, what: str) -> float:
    v = args[key]
    if not is_number(v) or not math.isfinite(v) or not lo <= v <= hi:
        raise RequestError(f"args.{key}", f"expected {what} in [{lo:g}, {hi:g}], got {describe(v)}")
    return float(v)


def _attitude_args(args: dict, cfg=None) -> dict:
    """An attitude (yaw_deg, pitch_deg, roll_deg: the camera relative to the base, intrinsic
    z-y'-x'', docs/mavlink.md) within the joint range of the running config -- refused, never
    clamped -- or rates (*_rate_deg_s); optional per-axis follow settings."""
    from ..modes.attitude import AttitudeError, AttitudeKinematics, euler_to_matrix
    reject_unknown_keys(args, _ANGLE_KEYS + _RATE_KEYS + ("follow",))
    out: dict[str, Any] = {}
    if "follow" in args:
        out["follow"] = _follow_settings(args["follow"], "args.follow")
    angles = [k for k in _ANGLE_KEYS if k in args]
    rates = [k for k in _RATE_KEYS if k in args]
    if angles and rates:
        raise RequestError("args", "expected an attitude (yaw_deg, pitch_deg[, roll_deg]) or "
                                   "rates (*_rate_deg_s), not both")
    if rates:
        out["rates_deg_s"] = tuple(
            _number(args, k, -ATTITUDE_RATE_MAX_DEG_S, ATTITUDE_RATE_MAX_DEG_S, "a rate (deg/s)")
            if k in args else 0.0 for k in _RATE_KEYS)
        return out
    for k in ("yaw_deg", "pitch_deg"):
        if k not in args:
            raise RequestError(f"args.{k}", "missing required key")
    yaw, pitch = (_number(args, k, -180.0, 180.0, "an angle (deg)") for k in ("yaw_deg", "pitch_deg"))
    roll = _number(args, "roll_deg", -180.0, 180.0, "an angle (deg)") if "roll_deg" in args else 0.0
    base = cfg if cfg is not None else _config.Config(calibration=_config.CalibrationConfig(file=""))
    try:
        AttitudeKinematics(base).joints_for_attitude(
            euler_to_matrix(math.radians(yaw), math.radians(pitch), math.radians(roll)))
    except AttitudeError as exc:
        raise RequestError("args", f"attitude yaw {yaw:g}, pitch {pitch:g}, roll {roll:g} deg "
                                   f"{exc}") from None
    out["attitude_deg"] = (yaw, pitch, roll)
    return out


def _section_args(cls: type, section: str) -> Schema:
    """Live tuning of one config section (set_feedforward, set_pid): any non-empty subset of
    its keys, each checked by the config loader against the schema (the same message as a
    bad config file); the keys not given keep their running values."""
    keys = tuple(f.name for f in dataclasses.fields(cls))

    def check(args: dict, cfg=None) -> dict:
        reject_unknown_keys(args, keys)
        if not args:
            raise RequestError("args", f"expected at least one of {quote_list(keys)}")
        source = section
        loader = _config._Loader(source, Path.cwd())
        value = loader.dataclass_value(cls, dict(args), "args")
        if loader.errors:
            field, _, message = loader.errors[0][len(source) + 2:].partition(": ")
            raise RequestError(field, message)
        if cls is PidConfig and "kp" in args:
            # the PID's proportional part closes the same delayed loop as the P law's lambda:
            # the same stability bound (docs/ui.md, "Gain limits")
            fps = cfg.camera.fps if cfg is not None else _config.CameraConfig().fps
            kp_max = _config.gain_limit_per_s(fps)
            if value.kp > kp_max:
                raise RequestError("args.kp", f"expected a value <= {kp_max:g} (kp / camera.fps"
                                              f" <= {_config.GAIN_PER_FRAME_MAX:g} at {fps:g} "
                                              f"Hz, as lambda0), got {value.kp:g}")
        return {k: getattr(value, k) for k in args}
    return check


# A jog step: at most this far per command (the operator taps again for more).
JOG_MAX_STEP_DEG = 10.0


def _jog_args(args: dict, cfg=None) -> dict:
    reject_unknown_keys(args, ("joint", "delta_deg"))
    joint, delta = args.get("joint"), args.get("delta_deg")
    if joint is None or delta is None:
        raise RequestError("args.joint" if joint is None else "args.delta_deg",
                           "missing required key")
    if isinstance(joint, bool) or joint not in (0, 1, 2):
        raise RequestError("args.joint", f"expected 0 (yaw), 1 (pitch) or 2 (roll), "
                                         f"got {describe(joint)}")
    if not is_number(delta) or not math.isfinite(delta) or abs(delta) > JOG_MAX_STEP_DEG \
            or delta == 0:
        raise RequestError("args.delta_deg", f"expected a non-zero number of degrees in "
                                             f"[-{JOG_MAX_STEP_DEG:g}, {JOG_MAX_STEP_DEG:g}], "
                                             f"got {describe(delta)}")
    return {"joint": int(joint), "delta_deg": float(delta)}


# ---- the table ------------------------------------------------------------------------------

ANY_STATE = frozenset(State)
NOT_IN_FAULT = frozenset(s for s in State if s is not State.FAULT)


@dataclass(frozen=True)
class CommandSpec:
    """One operator command: its argument schema, the states that accept it, what it does."""

    kind: CommandKind
    check_args: Schema
    states: frozenset          # the controller states that accept it (others: refused)
    help: str

    @property
    def handler_name(self) -> str:
        """The controller's method that runs it."""
        return f"cmd_{self.kind.value}"

    def validate(self, args: Any, cfg: _config.Config | None = None) -> dict[str, Any]:
        """The command's arguments, checked and normalized against the running config
        ``cfg`` (None: the defaults); RequestError naming the field."""
        if not isinstance(args, dict):
            raise RequestError("args", f"expected an object, got {describe(args)}")
        return self.check_args(args, cfg)


def _spec(kind: CommandKind, states: frozenset, help: str,
          check_args: Schema | None = None) -> CommandSpec:
    return CommandSpec(kind, check_args or _no_args(kind), states, help)


K = CommandKind
COMMANDS: dict[CommandKind, CommandSpec] = {s.kind: s for s in (
    _spec(K.HOLD, NOT_IN_FAULT, "lock on the current view now (DCT mode: servo to it)"),
    _spec(K.RELEASE, ANY_STATE, "stop servoing; the servos hold where they are"),
    _spec(K.REACQUIRE, NOT_IN_FAULT, "drop the lock and detect afresh"),
    _spec(K.HOME, NOT_IN_FAULT, "go to the home pose"),
    _spec(K.ENABLE, ANY_STATE, "servo pulses on"),
    _spec(K.DISABLE, ANY_STATE, "servo pulses off (limp)"),
    _spec(K.CLEAR_FAILSAFE, ANY_STATE, "leave a latched firmware failsafe (the servos hold; "
                                       "enable to move)"),
    # not in FAULT: the loop is not servoing, and a gain change cannot be seen to act
    _spec(K.SET_GAINS, NOT_IN_FAULT, "the adaptive gain: lambda0 (at most 0.25 * camera.fps), "
                                     "lambda_inf, slope (1/s)", _gains_args),
    _spec(K.SET_FEEDFORWARD, NOT_IN_FAULT, "tune the feedforward law live: any of "
          "control.feedforward's keys", _section_args(FeedForwardConfig, "set_feedforward")),
    _spec(K.SET_PID, NOT_IN_FAULT, "tune the pid law live: any of kp, ki, kd",
          _section_args(PidConfig, "set_pid")),
    _spec(K.JOG, NOT_IN_FAULT, "move one joint by hand by delta_deg (releases the lock; "
          "speed-limited)", _jog_args),
    _spec(K.SAVE_VIEW, NOT_IN_FAULT, "save the current view under a name", _view_name_args),
    _spec(K.GOTO_VIEW, NOT_IN_FAULT, "go to a saved view", _view_name_args),
    _spec(K.LIST_VIEWS, NOT_IN_FAULT, "the saved views' names"),
    _spec(K.DELETE_VIEW, NOT_IN_FAULT, "delete a saved view", _view_name_args),
    _spec(K.SET_MODE, NOT_IN_FAULT, "switch the control mode (hold, centre, slew, dct, follow)",
          _mode_args),
    _spec(K.SELECT_TARGET, NOT_IN_FAULT, "centre on the features in rect_px (or the cluster)",
          _target_args),
    # not while homing: the move would start from where the homing move leaves the joints
    _spec(K.SET_ATTITUDE, NOT_IN_FAULT - {State.HOME},
          "a planned move to a camera attitude relative to the base (yaw_deg, pitch_deg, "
          "roll_deg), or rates (*_rate_deg_s); then hold (or follow) the view there",
          _attitude_args),
    _spec(K.SET_FOLLOW, NOT_IN_FAULT, "per axis (yaw, pitch, roll) hold the view or follow the "
                                      "hand (the follow mode)", _follow_args),
    _spec(K.STOP, ANY_STATE, "shut the controller down cleanly"),
)}
del K
assert set(COMMANDS) == set(CommandKind), "every CommandKind has its entry in COMMANDS"


def validate_command(kind: CommandKind, args: Any,
                     cfg: _config.Config | None = None) -> dict[str, Any]:
    """COMMANDS[kind].validate(args, cfg)."""
    return COMMANDS[kind].validate(args, cfg)
