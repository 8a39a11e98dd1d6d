"""The MAVLink Gimbal Protocol v2 endpoint: a gimbal manager and its device in one component.

Off unless ``mavlink.endpoint`` (or ``--mavlink`` on ``run`` and ``sim``) is set; needs the
optional extra ``mavlink`` (pymavlink), imported only then. docs/mavlink.md has the message
rates, the command mapping and how to connect QGroundControl and MAVSDK.

Sent (on the controller's clock, so the simulator's virtual clock paces it too):
HEARTBEAT (MAV_TYPE_GIMBAL) at ``heartbeat_hz``, GIMBAL_MANAGER_STATUS at ``status_hz``,
GIMBAL_DEVICE_ATTITUDE_STATUS at ``attitude_hz`` (the camera's attitude relative to the base
from the host's servo estimate, modes/attitude.py; angular velocity; failure flags from the
fault state), GIMBAL_MANAGER_INFORMATION and GIMBAL_DEVICE_INFORMATION on request.

Received: COMMAND_LONG / COMMAND_INT (answered with COMMAND_ACK when addressed to us, or
broadcast and handled) and GIMBAL_MANAGER_SET_ATTITUDE. Every command goes to the controller
as an operator :class:`~gimbal_vbac.telemetry.Command` through ``Controller.command`` -- the
path of the control socket -- so the states and the argument checks stay in the command
table (service/commands.py); the table's verdict is turned into the MAV_RESULT: arguments
refused (an attitude outside the joint range: never clamped) -> DENIED, not in this state ->
TEMPORARILY_REJECTED, applied -> ACCEPTED, failed -> FAILED.

I/O: pymavlink's own connection (mavutil.mavlink_connection) parses the connection string
(udpin/udpout/tcp/serial) and frames and decodes the bytes; its sockets and serial ports are
non-blocking (UDP setblocking(False), serial timeout=0), and we read only when the event
loop says the descriptor is readable (``loop.add_reader``), a bounded number of messages per
wake-up, so the endpoint never blocks the controller's loop. (Parsing datagrams ourselves
from an asyncio endpoint would work for UDP only; this way serial and TCP come for free.)
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from ..config import Config
from ..errors import UsageError
from ..modes.attitude import AttitudeKinematics, matrix_to_euler, matrix_to_quaternion, \
    quaternion_to_matrix, AttitudeError
from ..control.wrist import Wrist
from ..telemetry import Command, CommandKind, CommandResult, State
from .commands import COMMANDS, RequestError

log = logging.getLogger(__name__)

__all__ = ["MavlinkEndpoint", "MavlinkStats", "GIMBAL_DEVICE_ID", "open_endpoint_module",
           "mavlink_endpoint_arg"]

#: Our gimbal device's id in the manager's messages: manager and device are one component,
#: so the device gets a number 1-6 (the protocol's rule for non-MAVLink gimbal devices).
GIMBAL_DEVICE_ID = 1
# Messages handled per readable wake-up at most (the rest on the next loop iteration).
MAX_MESSAGES_PER_WAKEUP = 64
# A streamed GIMBAL_MANAGER_SET_ATTITUDE repeating the last one within this time is not a
# new goal (a new plan would restart the move from rest every message).
REPEAT_WINDOW_S = 1.0
# TRACK_POINT with a radius smaller than this many capture pixels gets a box of twice this
# side: the TUI's tap selects an 80 px box too.
TRACK_POINT_MIN_HALF_PX = 40.0

# MAVLink constants (common.xml) used here, by value, so this module imports without
# pymavlink (the names are in docs/mavlink.md).
MAV_TYPE_GIMBAL = 26
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
MAV_RESULT_ACCEPTED, MAV_RESULT_TEMPORARILY_REJECTED, MAV_RESULT_DENIED = 0, 1, 2
MAV_RESULT_UNSUPPORTED, MAV_RESULT_FAILED = 3, 4
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW = 1000
MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE = 1001
MAV_CMD_CAMERA_TRACK_POINT = 2004
MAV_CMD_CAMERA_TRACK_RECTANGLE = 2005
MAV_CMD_CAMERA_STOP_TRACKING = 2010
MSG_HEARTBEAT = 0
MSG_GIMBAL_MANAGER_INFORMATION = 280
MSG_GIMBAL_MANAGER_STATUS = 281
MSG_GIMBAL_DEVICE_INFORMATION = 283
MSG_GIMBAL_DEVICE_ATTITUDE_STATUS = 285
FLAG_RETRACT, FLAG_NEUTRAL = 1, 2
FLAG_ROLL_LOCK, FLAG_PITCH_LOCK, FLAG_YAW_LOCK = 4, 8, 16
FLAG_YAW_IN_VEHICLE_FRAME, FLAG_YAW_IN_EARTH_FRAME = 32, 64
# GIMBAL_MANAGER_CAP_FLAGS / GIMBAL_DEVICE_CAP_FLAGS (same bits): neutral, roll/pitch/yaw
# axis, follow and lock each.
CAP_FLAGS = 2 | 4 | 8 | 16 | 32 | 64 | 128 | 256 | 512 | 1024
ERR_AT_ROLL_LIMIT, ERR_AT_PITCH_LIMIT, ERR_AT_YAW_LIMIT = 1, 2, 4
ERR_MOTOR, ERR_SOFTWARE, ERR_COMMS = 32, 64, 128
MAV_SEVERITY_WARNING = 4

_LOCK_FLAGS = (FLAG_YAW_LOCK, FLAG_PITCH_LOCK, FLAG_ROLL_LOCK)     # joint order
_AXES = ("yaw", "pitch", "roll")


def open_endpoint_module():
    """pymavlink's mavutil, MAVLink 2 (the gimbal messages have ids above 255); UsageError
    with one line when the optional extra is not installed."""
    # pymavlink picks MAVLink 1 or 2 modules from this variable when a connection sets the
    # dialect (mavutil.set_dialect); only the v2 modules know the Gimbal Protocol v2.
    os.environ.setdefault("MAVLINK20", "1")
    try:
        from pymavlink import mavutil
    except ImportError:
        raise UsageError("mavlink.endpoint: needs pymavlink; install the extra: "
                         "pip install 'gimbal_vbac[mavlink]'") from None
    return mavutil


def mavlink_endpoint_arg(endpoint: str) -> str:
    """--mavlink ENDPOINT (run, sim): a pymavlink connection string, with the extra installed
    (checked before anything starts); UsageError naming the flag."""
    if not endpoint.strip():
        raise UsageError("--mavlink: expected a pymavlink connection string such as "
                         "'udpout:127.0.0.1:14550', got ''")
    try:
        open_endpoint_module()
    except UsageError as exc:
        raise UsageError(str(exc).replace("mavlink.endpoint", "--mavlink", 1)) from None
    return endpoint


@dataclass
class MavlinkStats:
    """Counters of the endpoint (tests, logs)."""

    received: int = 0
    bad_data: int = 0
    commands: int = 0
    acks: dict = field(default_factory=dict)        # MAV_RESULT -> count
    sent: dict = field(default_factory=dict)        # message name -> count


class MavlinkEndpoint:
    """The endpoint for one controller; ``async with`` it around ``controller.run()``.

    controller: the :class:`~gimbal_vbac.service.controller.Controller` (its ``command``,
    ``snapshot``, ``clock``, ``core.servo`` and ``modes``); cfg: the config (``mavlink.*``);
    endpoint: a pymavlink connection string (default ``mavlink.endpoint``).
    """

    def __init__(self, controller: Any, cfg: Config, endpoint: Optional[str] = None):
        self.controller = controller
        self.cfg = cfg
        self.mcfg = cfg.mavlink
        self.endpoint = endpoint if endpoint is not None else self.mcfg.endpoint
        if not self.endpoint:
            raise UsageError("mavlink.endpoint: no connection string")
        self.clock = controller.clock
        self.kin = AttitudeKinematics(cfg)
        self.wrist = Wrist(cfg)
        self.stats = MavlinkStats()
        self.primary = (0, 0)                # (sysid, compid) in primary control
        self.secondary = (0, 0)
        self.conn = None
        self._mavutil = None
        self._fd: Optional[int] = None
        self._tasks: set[asyncio.Task] = set()
        self._ticker: Optional[asyncio.Task] = None
        self._t0 = self.clock.now()
        self._last_set_attitude: Optional[tuple[dict, float]] = None

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> "MavlinkEndpoint":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def start(self) -> None:
        mavutil = open_endpoint_module()
        self._mavutil = mavutil
        try:
            self.conn = mavutil.mavlink_connection(
                self.endpoint, source_system=self.mcfg.system_id,
                source_component=self.mcfg.component_id, dialect="common")
        except Exception as exc:      # pymavlink raises whatever its transport raises
            raise UsageError(f"mavlink.endpoint: cannot open {self.endpoint!r}: "
                             f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
        self._fd = getattr(self.conn, "fd", None)
        loop = asyncio.get_running_loop()
        if self._fd is not None:
            loop.add_reader(self._fd, self._on_readable)
        self._t0 = self.clock.now()
        self._ticker = loop.create_task(self._tick(), name="mavlink-tx")
        log.info("MAVLink endpoint %s (system %d, component %d)", self.endpoint,
                 self.mcfg.system_id, self.mcfg.component_id)

    async def close(self) -> None:
        if self._fd is not None:
            try:
                asyncio.get_running_loop().remove_reader(self._fd)
            except (RuntimeError, ValueError):
                pass
            self._fd = None
        for t in list(self._tasks) + ([self._ticker] if self._ticker else []):
            t.cancel()
        for t in list(self._tasks) + ([self._ticker] if self._ticker else []):
            try:
                await t
            except (asyncio.CancelledError, Exception):
                pass
        self._tasks.clear()
        self._ticker = None
        if self.conn is not None:
            try:
                self.conn.close()
            except OSError:
                pass
            self.conn = None

    # ------------------------------------------------------------------ sending

    def time_boot_ms(self) -> int:
        return int((self.clock.now() - self._t0) * 1000.0) & 0xFFFFFFFF

    def _send(self, name: str, msg) -> None:
        try:
            self.conn.mav.send(msg)
        except OSError as exc:     # a gone peer (udpout: ECONNREFUSED) must not stop the loop
            log.debug("mavlink send %s: %s", name, exc)
            return
        self.stats.sent[name] = self.stats.sent.get(name, 0) + 1

    async def _tick(self) -> None:
        """The periodic messages, each on its own grid of the controller clock."""
        periods = {"HEARTBEAT": 1.0 / self.mcfg.heartbeat_hz,
                   "GIMBAL_MANAGER_STATUS": 1.0 / self.mcfg.status_hz,
                   "GIMBAL_DEVICE_ATTITUDE_STATUS": 1.0 / self.mcfg.attitude_hz}
        senders = {"HEARTBEAT": self.send_heartbeat,
                   "GIMBAL_MANAGER_STATUS": self.send_manager_status,
                   "GIMBAL_DEVICE_ATTITUDE_STATUS": self.send_attitude_status}
        t = self.clock.now()
        due = {k: t for k in periods}
        while True:
            now = self.clock.now()
            for k, t_due in due.items():
                if now >= t_due - 1e-9:
                    senders[k]()
                    # stay on the grid; after a stall (longer than a period) restart it
                    nxt = t_due + periods[k]
                    due[k] = nxt if nxt > now else now + periods[k]
            await self.clock.sleep(max(0.0, min(due.values()) - self.clock.now()))

    def send_heartbeat(self) -> None:
        state = self.controller.snapshot().state
        status = MAV_STATE_CRITICAL if state is State.FAULT else (
            MAV_STATE_STANDBY if state is State.IDLE else MAV_STATE_ACTIVE)
        self._send("HEARTBEAT", self.conn.mav.heartbeat_encode(
            MAV_TYPE_GIMBAL, MAV_AUTOPILOT_INVALID, 0, 0, status))

    def gimbal_flags(self) -> int:
        """Lock flags of the held axes (the follow mode's followed axes have none), and the
        frame of our attitude: relative to the base (the vehicle)."""
        modes = self.controller.modes
        follow = modes.follow.axes if modes.mode == "follow" else np.zeros(3, bool)
        flags = FLAG_YAW_IN_VEHICLE_FRAME
        for i, lock in enumerate(_LOCK_FLAGS):
            if not follow[i]:
                flags |= lock
        return flags

    def send_manager_status(self) -> None:
        self._send("GIMBAL_MANAGER_STATUS", self.conn.mav.gimbal_manager_status_encode(
            self.time_boot_ms(), self.gimbal_flags(), GIMBAL_DEVICE_ID, *self.primary,
            *self.secondary))

    def attitude_now(self) -> tuple[np.ndarray, np.ndarray]:
        """(bRg, angular velocity in g, rad/s) from the host's estimate of the servos now
        (they report nothing back: docs/control.md, "Where the servos are")."""
        servo = self.controller.core.servo
        now = self.clock.now()
        q = servo.at(now)
        h = 0.02
        q_dot = (q - servo.at(now - h)) / h
        w_c = self.wrist.camera_jacobian(q)[3:] @ q_dot
        # g axes in camera coordinates: x_g = z_c, y_g = x_c, z_g = y_c
        w_g = np.array([w_c[2], w_c[0], w_c[1]])
        return self.kin.attitude(q), w_g

    def failure_flags(self) -> int:
        snap = self.controller.snapshot()
        flags = 0
        for limit, bit in zip(snap.at_limit, (ERR_AT_YAW_LIMIT, ERR_AT_PITCH_LIMIT,
                                              ERR_AT_ROLL_LIMIT)):
            if limit:
                flags |= bit
        link = snap.link
        if self.controller.link is not None:
            if not link.connected:
                flags |= ERR_COMMS
            elif link.failsafe or not link.enabled:
                flags |= ERR_MOTOR
        if snap.state is State.FAULT and not flags & (ERR_COMMS | ERR_MOTOR):
            flags |= ERR_SOFTWARE          # the camera / vision side
        return flags

    def send_attitude_status(self) -> None:
        R, w = self.attitude_now()
        self._send("GIMBAL_DEVICE_ATTITUDE_STATUS",
                   self.conn.mav.gimbal_device_attitude_status_encode(
                       0, 0, self.time_boot_ms(), self.gimbal_flags(),
                       [float(v) for v in matrix_to_quaternion(R)], float(w[0]), float(w[1]),
                       float(w[2]), self.failure_flags(), math.nan, math.nan, GIMBAL_DEVICE_ID))

    def _limits(self) -> dict:
        return self.kin.euler_limits_rad()

    def send_manager_information(self) -> None:
        lim = self._limits()
        self._send("GIMBAL_MANAGER_INFORMATION", self.conn.mav.gimbal_manager_information_encode(
            self.time_boot_ms(), CAP_FLAGS, GIMBAL_DEVICE_ID, *lim["roll"], *lim["pitch"],
            *lim["yaw"]))

    def send_device_information(self) -> None:
        from .. import __version__
        lim = self._limits()
        major, minor, patch = (list(int(p) for p in __version__.split(".")[:3]) + [0, 0, 0])[:3]
        self._send("GIMBAL_DEVICE_INFORMATION", self.conn.mav.gimbal_device_information_encode(
            self.time_boot_ms(), b"gimbal_vbac", b"3-servo vision gimbal", b"",
            major | (minor << 8) | (patch << 16), 0, 0, CAP_FLAGS, 0, *lim["roll"],
            *lim["pitch"], *lim["yaw"], GIMBAL_DEVICE_ID))

    def _statustext(self, text: str) -> None:
        self._send("STATUSTEXT", self.conn.mav.statustext_encode(
            MAV_SEVERITY_WARNING, text[:50].encode("ascii", "replace")))

    # ------------------------------------------------------------------ receiving

    def _on_readable(self) -> None:
        for _ in range(MAX_MESSAGES_PER_WAKEUP):
            try:
                msg = self.conn.recv_msg()
            except OSError as exc:
                log.debug("mavlink recv: %s", exc)
                return
            if msg is None:
                return
            self.message_received(msg)

    def message_received(self, msg) -> None:
        """Dispatch one decoded message to ``<type>_received`` (one method per type)."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.stats.bad_data += 1
            return
        self.stats.received += 1
        handler = getattr(self, f"{kind.lower()}_received", None)
        if handler is not None:
            handler(msg)

    def _for_us(self, target_system: int, target_component: int) -> tuple[bool, bool]:
        """(addressed to us or broadcast, addressed to us by component)."""
        ours_sys = target_system in (0, self.mcfg.system_id)
        return ours_sys and target_component in (0, self.mcfg.component_id), \
            ours_sys and target_component == self.mcfg.component_id

    def command_long_received(self, msg) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg, msg.command, p, flags=p[4], device=p[6])

    def command_int_received(self, msg) -> None:
        # COMMAND_INT: params 1-4 as floats, x, y integers, z float. MAVSDK sends the
        # PITCHYAW rate command this way, with the flags in x and the device id in z.
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._command(msg, msg.command, p, flags=msg.x, device=msg.z)

    def _command(self, msg, command: int, p: tuple, *, flags, device) -> None:
        ours, direct = self._for_us(msg.target_system, msg.target_component)
        if not ours:
            return
        self.stats.commands += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        handler = {
            MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW: self._cmd_pitchyaw,
            MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE: self._cmd_configure,
            MAV_CMD_CAMERA_TRACK_POINT: self._cmd_track_point,
            MAV_CMD_CAMERA_TRACK_RECTANGLE: self._cmd_track_rectangle,
            MAV_CMD_CAMERA_STOP_TRACKING: self._cmd_stop_tracking,
        }.get(command)
        if handler is None:
            if direct:          # a broadcast we do not handle is someone else's
                self._ack(command, MAV_RESULT_UNSUPPORTED, src)
            return
        result = handler(src, p, int(flags) if _finite(flags) else 0,
                         int(device) if _finite(device) else 0)
        if isinstance(result, int):
            self._ack(command, result, src)
        elif result is not None:       # a Command for the controller: ACK when it answers
            self._spawn(self._run_command(command, result, src))

    def _ack(self, command: int, result: int, src: tuple[int, int]) -> None:
        self.stats.acks[result] = self.stats.acks.get(result, 0) + 1
        self._send("COMMAND_ACK", self.conn.mav.command_ack_encode(
            command, result, 0, 0, src[0], src[1]))

    def _spawn(self, coro) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def verdict(self, cmd: Command) -> Optional[int]:
        """The command table's answer before the controller's: DENIED for arguments it
        refuses, TEMPORARILY_REJECTED in a state that does not take the command; None: send."""
        spec = COMMANDS[cmd.kind]
        try:
            spec.validate(cmd.args, self.cfg)
        except RequestError as exc:
            log.info("MAVLink %s refused: %s", cmd.kind.value, exc)
            text = exc.message           # STATUSTEXT holds 50 characters: the gist first
            k = text.find("needs joint ")
            self._statustext(f"out of range: {text[k + 12:]}" if k >= 0 else text)
            return MAV_RESULT_DENIED
        if self.controller.snapshot().state not in spec.states:
            return MAV_RESULT_TEMPORARILY_REJECTED
        return None

    async def _run_command(self, command: int, cmd: Command, src) -> None:
        code = self.verdict(cmd)
        if code is None:
            res: CommandResult = await self.controller.command(cmd)
            code = MAV_RESULT_ACCEPTED if res.ok else MAV_RESULT_FAILED
            if not res.ok:
                log.info("MAVLink %s failed: %s", cmd.kind.value, res.message)
        if command >= 0:
            self._ack(command, code, src)

    def _in_control(self, src: tuple[int, int]) -> bool:
        """Anyone while no one is in control; else only the primary or secondary."""
        return self.primary == (0, 0) or src in (self.primary, self.secondary)

    def _ours(self, device: int) -> bool:
        return device in (0, GIMBAL_DEVICE_ID, self.mcfg.component_id)

    # ---- the commands (each returns a MAV_RESULT, a Command for the controller, or None)

    def _cmd_request_message(self, src, p, flags, device):
        senders = {MSG_GIMBAL_MANAGER_INFORMATION: self.send_manager_information,
                   MSG_GIMBAL_DEVICE_INFORMATION: self.send_device_information,
                   MSG_GIMBAL_MANAGER_STATUS: self.send_manager_status,
                   MSG_GIMBAL_DEVICE_ATTITUDE_STATUS: self.send_attitude_status,
                   MSG_HEARTBEAT: self.send_heartbeat}
        send = senders.get(int(p[0])) if _finite(p[0]) else None
        if send is None:
            return MAV_RESULT_UNSUPPORTED
        # the ACK first, then the message (as the protocol's message-request sequence)
        self._ack(MAV_CMD_REQUEST_MESSAGE, MAV_RESULT_ACCEPTED, src)
        send()
        return None

    def _cmd_configure(self, src, p, flags, device):
        if not self._ours(int(p[6]) if _finite(p[6]) else 0):
            return MAV_RESULT_DENIED
        self.primary = _control_update(self.primary, p[0], p[1], src)
        self.secondary = _control_update(self.secondary, p[2], p[3], src)
        log.info("MAVLink control: primary %s, secondary %s", self.primary, self.secondary)
        self.send_manager_status()
        return MAV_RESULT_ACCEPTED

    def _current_euler_deg(self) -> np.ndarray:
        q = np.radians(self.controller.snapshot().q_deg)
        return np.degrees(matrix_to_euler(self.kin.attitude(q)))

    def _follow_of(self, flags: int) -> dict:
        return {a: ("hold" if flags & lock else "follow") for a, lock in zip(_AXES, _LOCK_FLAGS)}

    def _cmd_pitchyaw(self, src, p, flags, device):
        if not self._in_control(src):
            return MAV_RESULT_DENIED
        if not self._ours(device) or flags & FLAG_RETRACT or flags & FLAG_YAW_IN_EARTH_FRAME:
            return MAV_RESULT_DENIED       # no such device / no retract / no compass
        pitch, yaw, pitch_rate, yaw_rate = p[:4]
        args: dict = {"follow": self._follow_of(flags)}
        if flags & FLAG_NEUTRAL:
            args.update(yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0)
        elif _finite(pitch) or _finite(yaw):
            cur = self._current_euler_deg()
            args.update(yaw_deg=float(yaw) if _finite(yaw) else float(cur[0]),
                        pitch_deg=float(pitch) if _finite(pitch) else float(cur[1]),
                        roll_deg=0.0)
        elif _finite(pitch_rate) or _finite(yaw_rate):
            args.update(yaw_rate_deg_s=float(yaw_rate) if _finite(yaw_rate) else 0.0,
                        pitch_rate_deg_s=float(pitch_rate) if _finite(pitch_rate) else 0.0)
        else:
            return Command(CommandKind.SET_FOLLOW, args["follow"])
        return Command(CommandKind.SET_ATTITUDE, args)

    def _capture_rect(self, x0, y0, x1, y1) -> Optional[tuple]:
        w, h = self.controller.snapshot().capture_size
        if not all(_finite(v) and 0.0 <= v <= 1.0 for v in (x0, y0, x1, y1)) or not w or not h:
            return None
        return (x0 * w, y0 * h, x1 * w, y1 * h)

    def _cmd_track_point(self, src, p, flags, device):
        if not self._in_control(src):
            return MAV_RESULT_DENIED
        x, y, radius = p[:3]
        if not all(_finite(v) and 0.0 <= v <= 1.0 for v in (x, y)) or \
                not (_finite(radius) and 0.0 <= radius <= 1.0):
            return MAV_RESULT_DENIED
        w, h = self.controller.snapshot().capture_size
        half = max(radius * w, TRACK_POINT_MIN_HALF_PX)
        cx, cy = x * w, y * h
        rect = (max(0.0, cx - half), max(0.0, cy - half), min(float(w), cx + half),
                min(float(h), cy + half))
        return Command(CommandKind.SELECT_TARGET, {"rect_px": list(rect)})

    def _cmd_track_rectangle(self, src, p, flags, device):
        if not self._in_control(src):
            return MAV_RESULT_DENIED
        rect = self._capture_rect(*p[:4])
        if rect is None:
            return MAV_RESULT_DENIED
        return Command(CommandKind.SELECT_TARGET, {"rect_px": list(rect)})

    def _cmd_stop_tracking(self, src, p, flags, device):
        if not self._in_control(src):
            return MAV_RESULT_DENIED
        modes = self.controller.modes
        mode = "follow" if modes.follow.following and modes.mode == "follow" else "hold"
        if modes.mode == "centre":
            mode = "follow" if self.cfg.control.mode == "follow" else "hold"
        return Command(CommandKind.SET_MODE, {"mode": mode})

    # ---- messages

    def heartbeat_received(self, msg) -> None:
        pass

    def gimbal_manager_set_attitude_received(self, msg) -> None:
        ours, _ = self._for_us(msg.target_system, msg.target_component)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if not ours or not self._ours(msg.gimbal_device_id) or not self._in_control(src):
            return
        flags = int(msg.flags)
        args: dict = {"follow": self._follow_of(flags)}
        if flags & (FLAG_RETRACT | FLAG_YAW_IN_EARTH_FRAME):
            self._statustext("set_attitude: retract/earth frame not supported")
            return
        if flags & FLAG_NEUTRAL:
            args.update(yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0)
        elif all(_finite(v) for v in msg.q):
            try:
                yaw, pitch, roll = np.degrees(matrix_to_euler(quaternion_to_matrix(msg.q)))
            except AttitudeError as exc:
                self._statustext(f"set_attitude: {exc}")
                return
            args.update(yaw_deg=float(yaw), pitch_deg=float(pitch), roll_deg=float(roll))
        else:
            r = [float(v) if _finite(v) else 0.0 for v in
                 (msg.angular_velocity_z, msg.angular_velocity_y, msg.angular_velocity_x)]
            args.update(yaw_rate_deg_s=math.degrees(r[0]), pitch_rate_deg_s=math.degrees(r[1]),
                        roll_rate_deg_s=math.degrees(r[2]))
        now = self.clock.now()
        if self._last_set_attitude is not None:
            last, t_last = self._last_set_attitude
            if _same_args(last, args) and now - t_last < REPEAT_WINDOW_S:
                self._last_set_attitude = (args, now)
                return
        self._last_set_attitude = (args, now)
        self._spawn(self._run_command(-1, Command(CommandKind.SET_ATTITUDE, args), src))


def _finite(v) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def _same_args(a: dict, b: dict, tol: float = 1e-3) -> bool:
    if a.keys() != b.keys():
        return False
    for k in a:
        if isinstance(a[k], float):
            if abs(a[k] - b[k]) > tol:
                return False
        elif a[k] != b[k]:
            return False
    return True


def _control_update(current: tuple[int, int], sysid, compid, src) -> tuple[int, int]:
    """One (sysid, compid) pair of MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE: >= 0 sets it, -1
    leaves it, -2 puts the sender in control, -3 removes the sender if it is in control."""
    s = int(sysid) if _finite(sysid) else -1
    c = int(compid) if _finite(compid) else -1
    if s == -1 or c == -1:
        return current
    if s == -2 or c == -2:
        return tuple(src)
    if s == -3 or c == -3:
        return (0, 0) if tuple(src) == current else current
    return (s & 0xFF, c & 0xFF)
