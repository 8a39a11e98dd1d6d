"""asyncio serial link to the gimbal firmware (PROTOCOL.md), over USB CDC, a pty, TCP or a registered scheme.

Layers (as bellows/zigpy): :mod:`gimbal_vbac.link.protocol` (pure frames) ->
:class:`~gimbal_vbac.link.ports.Port` (a non-blocking file descriptor opened by
:func:`~gimbal_vbac.link.ports.open_port`) -> :class:`SerialLink` (handshake,
commands with replies, latest-wins setpoint streaming, status polling, heartbeats, reconnect,
statistics).

The event loop never blocks on the port: the port is opened in an executor thread, its fd is
non-blocking and watched with ``loop.add_reader`` / ``add_writer``. Setpoints are "latest
wins": while the previous bytes are still waiting to be written, a new setpoint replaces the
unsent one instead of queueing behind it (``stats.setpoints_superseded``); sequence numbers
are assigned when a frame is actually handed to the OS, so replacing one leaves no gap.

Units: joint angles in rad at the API; offsets and pulses in ticks of 0.5 us on the wire
(``offset_ticks = round(2 * (q_deg - zero_offset_deg) * us_per_deg)``; the direction is
applied by the firmware); times in seconds of ``time.monotonic()`` (``t_mono``).
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import logging
import math
import struct
import time
from dataclasses import dataclass, field
from typing import Callable, Optional


from . import protocol as P
from ..clock import Clock, MonotonicClock
from ..config import SerialConfig, ServoConfig
from .ports import LinkError, Port, open_port
from .units import calibration_from_config, joint_rate_to_ticks_s, joint_to_offsets_ticks

__all__ = ["SerialLink", "LinkStats"]

log = logging.getLogger(__name__)
# ---- timing and sizing constants (where each number comes from) -------------------------------

# Resend HELLO within the handshake timeout: bytes sent right after the port opens (DTR just
# asserted, the sketch's loop maybe still starting after a reset) can be lost.
HELLO_RETRY_S = 0.25
# Reply wait for a command: a full USB endpoint can block the 32U4's USB_Send for up to
# 250 ms (PROTOCOL.md §1); twice that, then the command is resent.
REPLY_TIMEOUT_S = 0.5
# Resends of an unanswered command (all commands are idempotent; setpoints are never resent).
COMMAND_RETRIES = 2
# No frame at all from the firmware for this long (with a PING at least every
# heartbeat_interval_s when idle and GET_STATUS every status_interval_s): the board reset or
# hung; the watchdog acts within 250 ms, so 1 s is four times that. Then reconnect.
RX_SILENCE_MIN_S = 1.0
# Setpoints are held back in the link (where a newer one can replace them) while the port is
# backlogged: Port.backlogged(), which knows how cdc-acm reports its queue (ports.py).
# Poll period of the output queue while backlogged.
OUT_POLL_S = 0.005
# Most commands waiting to be written; beyond this the port is not draining at all.
MAX_QUEUED_COMMANDS = 32
# close(): time allowed for queued bytes to drain before the port is closed.
CLOSE_FLUSH_S = 0.2
# Log a rejected setpoint at most this often (NAKs come at frame rate when latched).
NAK_LOG_INTERVAL_S = 1.0
# GET_STATUS stamps (host send times, PROTOCOL.md §4) kept for matching their echo.
MAX_STAMPS = 64
# The first firmware with PRESET_PULSES (protocol 3 since 0.4.0; 0.3.0 answers it NAK 1).
PRESET_MIN_FW = (0, 4, 0)


def frame_period_ms(frame_hz: float) -> int:
    """The firmware's servo frame period for serial.servos_frame_hz: a whole number of ms,
    3..20 (PROTOCOL.md §4 SET_FRAME_PERIOD): 50 Hz -> 20 ms, 333 Hz -> 3 ms (333.3 Hz)."""
    lo, hi = P.FRAME_PERIOD_MS_RANGE
    return max(lo, min(hi, round(1000.0 / float(frame_hz))))


async def _wait_event(event: asyncio.Event, clock: Clock, timeout_s: float) -> None:
    """Wait until ``event`` is set or ``timeout_s`` has passed on ``clock``."""
    if event.is_set():
        return
    waiter = asyncio.ensure_future(event.wait())
    sleeper = asyncio.ensure_future(clock.sleep(timeout_s))
    try:
        await asyncio.wait((waiter, sleeper), return_when=asyncio.FIRST_COMPLETED)
    finally:
        waiter.cancel()
        sleeper.cancel()


def _describe_cal(c: P.ServoCalibration) -> str:
    return (f"min/centre/max {c.min_ticks}/{c.centre_ticks}/{c.max_ticks} ticks, direction "
            f"{c.direction:+d}, max_speed {c.max_speed_ticks_s} ticks/s")


# ---- statistics ---------------------------------------------------------------------------------

@dataclass
class LinkStats:
    """Counters and last values of a link; :meth:`SerialLink.stats` returns a copy."""

    port: str = ""
    connected: bool = False
    protocol_version: Optional[int] = None
    fw_version: Optional[str] = None
    connects: int = 0                 # successful handshakes (the first one included)
    disconnects: int = 0              # connections lost (port vanished, silent firmware)
    last_error: Optional[str] = None
    frames_sent: int = 0
    bytes_sent: int = 0
    frames_received: int = 0
    bytes_received: int = 0
    setpoints_sent: int = 0
    setpoints_superseded: int = 0     # replaced by a newer one before they were written
    setpoints_not_connected: int = 0  # offered while no link was up
    naks: dict[int, int] = field(default_factory=dict)   # by NAK code
    last_nak: Optional[tuple[int, int]] = None          # (rejected type, code)
    reply_timeouts: int = 0
    rx_crc_errors: int = 0            # host-side decoder
    rx_framing_errors: int = 0
    rx_bad_payloads: int = 0          # CRC fine, but unknown type or wrong length
    unexpected_frames: int = 0        # replies matching no request
    pings_sent: int = 0
    rtt_last_s: Optional[float] = None
    rtt_min_s: Optional[float] = None
    rtt_max_s: Optional[float] = None
    rtt_mean_s: Optional[float] = None   # exponential mean, weight 1/8 (as TCP's SRTT)
    last_status: Optional[P.Status] = None
    last_status_t_mono: Optional[float] = None   # when it arrived, on the link clock (s)
    last_status_t_sent: Optional[float] = None   # when its GET_STATUS was written (echoed stamp)
    calibration_mismatches: tuple[str, ...] = ()
    # boot identity (PROTOCOL.md §4): the firmware's boot id and reset cause as last seen
    boot_id: Optional[int] = None
    reset_cause: Optional[int] = None
    reset_cause_name: Optional[str] = None
    firmware_resets: int = 0          # boots seen after the first one (a new boot id)
    frame_period_ms: Optional[int] = None        # servo frame period in force
    caps: Optional[P.Caps] = None                # the firmware's mechanical caps

    def copy(self) -> "LinkStats":
        return dataclasses.replace(self, naks=dict(self.naks))


# ---- the link -----------------------------------------------------------------------------------

@dataclass
class _Entry:
    msg: P.Message
    future: Optional[asyncio.Future] = None


class _Connection:
    """One open port: reader/writer registration, write queue, pending replies."""

    def __init__(self, link: "SerialLink", port: Port):
        self.link = link
        self.port = port
        self.loop = asyncio.get_running_loop()
        self.decoder = P.FrameDecoder()
        self.queue: collections.deque[_Entry] = collections.deque()
        self.setpoint_entry: Optional[_Entry] = None   # the unsent setpoint, if any
        self.out = b""                                 # frame being written
        self.pending: dict[int, tuple[int, asyncio.Future, float]] = {}
        self.lost = asyncio.Event()
        self.lost_reason = ""
        self.writer_on = False
        self.poll_handle: Optional[asyncio.TimerHandle] = None
        self.t_last_rx = link.clock.now()
        self.t_last_tx = 0.0
        self.loop.add_reader(port.fd, self._on_readable)

    # -- writing --

    def enqueue(self, msg: P.Message, want_reply: bool) -> Optional[asyncio.Future]:
        if self.lost.is_set():
            raise LinkError(f"link to {self.port.name} is down: {self.lost_reason}")
        fut = self.loop.create_future() if want_reply else None
        if isinstance(msg, P.SetTargets):
            if self.setpoint_entry is not None:
                self.setpoint_entry.msg = msg          # latest wins, keeps its place
                self.link._stats.setpoints_superseded += 1
                return None
            self.setpoint_entry = _Entry(msg)
            self.queue.append(self.setpoint_entry)
        else:
            if len(self.queue) >= MAX_QUEUED_COMMANDS:
                raise LinkError(f"{self.port.name}: {len(self.queue)} frames waiting, the port "
                                f"is not draining")
            self.queue.append(_Entry(msg, fut))
        self.flush()
        return fut

    def flush(self) -> None:
        if self.lost.is_set():
            return
        st = self.link._stats
        try:
            while True:
                fresh = None
                if not self.out:
                    if not self.queue:
                        break
                    if self.port.backlogged():
                        self._poll_later()
                        break
                    entry = self.queue[0]
                    if entry.future is not None and entry.future.done():
                        self.queue.popleft()             # timed out / cancelled while queued
                        continue
                    seq = self.link._seq
                    if isinstance(entry.msg, P.GetStatus):
                        # stamped when it is written: STATUS echoes it, and the round trip
                        # of this very request times the firmware clock sample
                        entry.msg = P.GetStatus(self.link._stamp_status())
                    self.out = P.encode_frame(entry.msg, seq)
                    fresh = (entry, seq)
                n = self.port.write(self.out)
                if fresh is not None:
                    if n == 0:
                        # Nothing of it went out: leave it queued (a newer setpoint may still
                        # replace it) and keep its sequence number unused.
                        self.out = b""
                        self._want_writable(True)
                        return
                    entry, seq = fresh
                    self.queue.popleft()
                    self.link._next_seq()
                    st.frames_sent += 1
                    if entry is self.setpoint_entry:
                        self.setpoint_entry = None
                        st.setpoints_sent += 1
                    if entry.future is not None:
                        old = self.pending.pop(seq, None)
                        if old is not None and not old[1].done():
                            old[1].set_exception(LinkError("sequence number reused"))
                        self.pending[seq] = (entry.msg.TYPE, entry.future, time.monotonic())
                st.bytes_sent += n
                self.t_last_tx = self.link.clock.now()
                self.out = self.out[n:]
                if self.out:
                    self._want_writable(True)
                    return
            self._want_writable(False)
        except OSError as exc:
            self.mark_lost(f"write failed: {exc.strerror or exc}")

    def _want_writable(self, on: bool) -> None:
        if on and not self.writer_on:
            self.loop.add_writer(self.port.fd, self.flush)
        elif not on and self.writer_on:
            self.loop.remove_writer(self.port.fd)
        self.writer_on = on

    def _poll_later(self) -> None:
        if self.poll_handle is None or self.poll_handle.cancelled():
            def again():
                self.poll_handle = None
                self.flush()
            self.poll_handle = self.loop.call_later(OUT_POLL_S, again)

    # -- reading --

    def _on_readable(self) -> None:
        data = self.port.read()
        if data is None:
            self.mark_lost("the port vanished (unplugged, or the peer closed it)")
            return
        if not data:
            return
        st = self.link._stats
        st.bytes_received += len(data)
        for item in self.decoder.feed(data):
            if isinstance(item, P.WireFrameError):
                if item.kind == "crc":
                    st.rx_crc_errors += 1
                else:
                    st.rx_framing_errors += 1
                log.debug("%s: discarded a frame: %s", self.port.name, item.reason)
                continue
            st.frames_received += 1
            try:
                msg = P.decode_message(item)
            except P.WireError as exc:
                st.rx_bad_payloads += 1
                log.warning("%s: %s", self.port.name, exc)
                continue
            # Only a valid message shows the firmware is there: a peer sending garbage (or
            # a device that is not our firmware) must not keep the link "up".
            self.t_last_rx = self.link.clock.now()
            self.link._on_message(self, item.seq, msg)

    # -- teardown --

    def mark_lost(self, reason: str) -> None:
        if self.lost.is_set():
            return
        self.lost_reason = reason
        self.lost.set()
        self.detach()
        for _, fut, _ in self.pending.values():
            if not fut.done():
                fut.set_exception(LinkError(f"link to {self.port.name} lost: {reason}"))
        self.pending.clear()
        for e in self.queue:
            if e.future is not None and not e.future.done():
                e.future.set_exception(LinkError(f"link to {self.port.name} lost: {reason}"))
        self.queue.clear()
        self.setpoint_entry = None

    def detach(self) -> None:
        try:
            self.loop.remove_reader(self.port.fd)
            if self.writer_on:
                self.loop.remove_writer(self.port.fd)
        except (ValueError, OSError):
            pass
        self.writer_on = False
        if self.poll_handle is not None:
            self.poll_handle.cancel()
        self.port.close()


_REPLY_FOR = {P.Hello.TYPE: P.HelloReply, P.GetStatus.TYPE: P.Status, P.Ping.TYPE: P.Pong}


class SerialLink:
    """The host end of the firmware link, configured by ``serial`` and ``servos``.

    ::

        link = SerialLink(cfg.serial, cfg.servos)
        hello = await link.connect()         # LinkError on timeout / version mismatch
        await link.enable()
        link.send_joint_targets(q_rad)       # at frame rate; never blocks, latest wins
        link.stats()                         # LinkStats copy
        await link.close()

    After a successful connect, the link polls STATUS, sends heartbeats when idle and reopens
    the port with back-off when it vanishes. Commands raise LinkError when the firmware
    refuses (NAK, with its reason) or does not answer.
    """

    def __init__(self, serial: SerialConfig, servos: tuple[ServoConfig, ...], *,
                 opener: Callable[[str, int], Port] = open_port,
                 reply_timeout_s: float = REPLY_TIMEOUT_S, clock: Optional[Clock] = None):
        if len(servos) != P.SERVO_COUNT:
            raise ValueError(f"expected {P.SERVO_COUNT} servo configs, got {len(servos)}")
        if serial.heartbeat_interval_s * 1000.0 >= serial.hold_ms:
            # An idle host would trip the firmware's failsafe between two heartbeats.
            raise ValueError(f"serial.heartbeat_interval_s ({serial.heartbeat_interval_s:g} s) "
                             f"must be shorter than serial.hold_ms ({serial.hold_ms} ms)")
        if serial.release_ms < serial.hold_ms:
            raise ValueError(f"serial.release_ms ({serial.release_ms} ms) must be at least "
                             f"serial.hold_ms ({serial.hold_ms} ms)")
        self.cfg = serial
        self.servos = tuple(servos)
        # Heartbeats, status polls, the silence check and reconnect back-off run on this clock
        # (virtual in the simulator, so they fire at the same simulated times in every run);
        # reply timeouts stay on the wall clock: a peer that does not answer is a real stall.
        self.clock: Clock = clock or MonotonicClock()
        self._opener = opener
        self.reply_timeout_s = reply_timeout_s
        self._seq = 0
        self._conn: Optional[_Connection] = None
        self._stats = LinkStats(port=serial.port)
        self._hello: Optional[P.HelloReply] = None
        self._tasks: list[asyncio.Task] = []
        self._closing = False
        self._connected_evt: Optional[asyncio.Event] = None
        self._ping_sent: dict[bytes, float] = {}
        self._ping_counter = 0
        self._t_nak_log = -math.inf
        self._status_sent: dict[int, float] = {}   # GET_STATUS stamp -> when written
        self.fatal_error: Optional[LinkError] = None

    # ---- public state ----

    @property
    def connected(self) -> bool:
        return self._conn is not None and not self._conn.lost.is_set()

    @property
    def hello(self) -> Optional[P.HelloReply]:
        """The firmware's last HELLO_REPLY (versions, flags, calibration in force)."""
        return self._hello

    @property
    def last_status(self) -> Optional[P.Status]:
        return self._stats.last_status

    @property
    def in_process_peer(self):
        """The in-process device behind the port (the simulated firmware behind sim://), else None."""
        return self._conn.port.peer if self._conn is not None else None

    def stats(self) -> LinkStats:
        return self._stats.copy()

    async def wait_connected(self, timeout_s: Optional[float] = None) -> None:
        if self._connected_evt is None:
            raise LinkError("link not started: call connect() first")
        await asyncio.wait_for(self._connected_evt.wait(), timeout_s)

    # ---- lifecycle ----

    async def connect(self) -> P.HelloReply:
        """Open the port, handshake, push the failsafe settings, check the calibration; then
        keep the link up (status, heartbeats, reconnect) until :meth:`close`."""
        if self._tasks:
            raise LinkError("already connected")
        self._closing = False
        self._connected_evt = asyncio.Event()
        hello = await self._open_and_setup()
        self._tasks = [asyncio.get_running_loop().create_task(self._supervise(),
                                                              name="serial-link")]
        return hello

    async def close(self) -> None:
        """Stop the background tasks, drain queued bytes briefly, close the port."""
        self._closing = True
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception):
                pass
        self._tasks = []
        conn, self._conn = self._conn, None
        if conn is not None and not conn.lost.is_set():
            deadline = time.monotonic() + CLOSE_FLUSH_S
            while (conn.out or conn.queue or conn.port.out_waiting()) \
                    and time.monotonic() < deadline:
                await asyncio.sleep(OUT_POLL_S)
            conn.mark_lost("closed")
        self._stats.connected = False
        if self._connected_evt is not None:
            self._connected_evt.clear()

    async def __aenter__(self) -> "SerialLink":
        await self.connect()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # ---- commands ----

    async def enable(self) -> None:
        """Start the pulses from the last commanded pulse (nothing moves until a setpoint)."""
        await self._command(P.Enable())

    async def disable(self) -> None:
        """Stop the pulses (servos go limp)."""
        await self._command(P.Disable())

    async def home(self) -> None:
        """Slew to the centre pulses."""
        await self._command(P.Home())

    async def clear_failsafe(self) -> None:
        """Leave a latched failsafe; the next setpoint is approached from the current pulses."""
        await self._command(P.ClearFailsafe())

    async def preset(self, q_rad) -> None:
        """Tell the disabled firmware where the servos are, so that the next :meth:`enable`
        starts there and moves nothing (PRESET_PULSES, PROTOCOL.md §4): joint angles (rad,
        (3,)) converted as :meth:`send_joint_targets` converts them; the firmware sets its
        commanded pulses and targets to them, clamped into its calibration range (at-limit
        flags in the next STATUS). Needed after a firmware reset, which leaves the pulses at
        the centres while the unpowered servos stayed where the host last put them.

        Only while disabled and not latched: after a reset it always is; otherwise DISABLE
        first, or CLEAR_FAILSAFE when the failsafe is latched (the firmware's own pulses are
        then where it left the servos). Raises ValueError for angles that are not 3 finite
        numbers, LinkError when not connected, without an answer, or when the firmware
        refuses (its NAK reason: "wrong state" while enabled or latched; "unknown type" from
        firmware older than 0.4.0, fatal: flash the firmware)."""
        await self._command(P.PresetPulses(joint_to_offsets_ticks(q_rad, self.servos)))

    async def save_calibration(self) -> None:
        """Store the calibration and failsafe settings in force in the firmware's EEPROM."""
        await self._command(P.SaveCalibration())

    async def set_calibration(self, servo: int, cal: P.ServoCalibration) -> None:
        await self._command(P.SetCalibration(servo, cal))

    async def get_status(self) -> P.Status:
        return await self._command(P.GetStatus())

    async def ping(self, data: bytes = b"") -> float:
        """Round-trip time in seconds of one PING."""
        t0 = time.monotonic()
        await self._command(P.Ping(data))
        rtt = time.monotonic() - t0
        self._record_rtt(rtt)
        return rtt

    def send_joint_targets(self, q_rad, rate_rad_s=None,
                            max_step_ticks: Optional[int] = None) -> bool:
        """Stream a setpoint: joint angles (rad, (3,)) and optionally joint rates (rad/s, (3,))
        that the firmware extrapolates the target with for up to 60 ms. Returns False when no
        link is up. Never blocks; an unsent older setpoint is replaced (latest wins)."""
        rates = None if rate_rad_s is None else joint_rate_to_ticks_s(rate_rad_s, self.servos)
        return self.send_offsets(joint_to_offsets_ticks(q_rad, self.servos), max_step_ticks,
                                 rates)

    def send_offsets(self, offsets_ticks, max_step_ticks: Optional[int] = None,
                     rates_ticks_s=None) -> bool:
        """Stream a setpoint as raw offsets (ticks from the centre, before direction), with
        optional max_step (ticks per 20 ms period) and rates (ticks/s)."""
        msg = P.SetTargets(tuple(int(o) for o in offsets_ticks), max_step_ticks,
                           None if rates_ticks_s is None else tuple(int(r) for r in rates_ticks_s))
        if not self.connected:
            self._stats.setpoints_not_connected += 1
            return False
        try:
            self._conn.enqueue(msg, want_reply=False)
        except LinkError:
            self._stats.setpoints_not_connected += 1
            return False
        return True

    # ---- internals ----

    def _next_seq(self) -> int:
        s = self._seq
        self._seq = (s + 1) % 256
        return s

    async def _request(self, conn: _Connection, msg: P.Message, timeout_s: float) -> P.Message:
        fut = conn.enqueue(msg, want_reply=True)
        try:
            return await asyncio.wait_for(asyncio.shield(fut), timeout_s)
        except asyncio.TimeoutError:
            self._stats.reply_timeouts += 1
            if not fut.done():
                fut.cancel()
            raise
        finally:
            for seq, (_, f, _) in list(conn.pending.items()):
                if f is fut:
                    del conn.pending[seq]

    async def _command(self, msg: P.Message, conn: Optional[_Connection] = None) -> P.Message:
        conn = conn or self._conn
        if conn is None or conn.lost.is_set():
            reason = f": {self._stats.last_error}" if self._stats.last_error else ""
            raise LinkError(f"not connected to {self.cfg.port}{reason}")
        for attempt in range(COMMAND_RETRIES + 1):
            try:
                reply = await self._request(conn, msg, self.reply_timeout_s)
            except asyncio.TimeoutError:
                if attempt < COMMAND_RETRIES:
                    log.info("%s: no reply to %s within %.1f s, resending", conn.port.name,
                             msg.NAME, self.reply_timeout_s)
                    continue
                raise LinkError(f"no reply to {msg.NAME} from {conn.port.name} within "
                                f"{self.reply_timeout_s:.1f} s ({COMMAND_RETRIES + 1} tries)") \
                    from None
            if isinstance(reply, P.Nak):
                self._raise_nak(conn, msg, reply)
            return reply
        raise AssertionError("unreachable")

    def _raise_nak(self, conn: _Connection, msg: P.Message, nak: P.Nak) -> None:
        """The one-line LinkError for a refused command: the firmware's reason, and what it
        means for this command."""
        detail, fatal = "", False
        if isinstance(msg, P.PresetPulses) and nak.code == P.NakCode.STATE:
            detail = " (enabled, or failsafe latched: only while disabled, after CLEAR_FAILSAFE)"
        elif isinstance(msg, P.PresetPulses) and nak.code == P.NakCode.UNKNOWN_TYPE:
            fw = self._hello.fw_version_str if self._hello else "?"
            need = ".".join(map(str, PRESET_MIN_FW))
            detail = (f" (firmware {fw} on {conn.port.name} predates it: flash firmware {need} "
                      f"or later from firmware/arduino)")
            fatal = True          # asking again cannot help
        elif nak.code == P.NakCode.STATE:
            detail = " (disabled or failsafe latched)"
        raise LinkError(f"firmware rejected {msg.NAME}: {nak.reason}{detail}", fatal=fatal)

    def _on_message(self, conn: _Connection, seq: int, msg: P.Message) -> None:
        st = self._stats
        if isinstance(msg, P.Status):
            st.last_status, st.last_status_t_mono = msg, self.clock.now()
            st.last_status_t_sent = self._status_sent.pop(msg.stamp, None)
            st.frame_period_ms = msg.period_ms
            if self._boot_seen(conn, msg.boot_id, msg.reset_cause, "STATUS"):
                # the port stayed open across the reset (a UART, a pty): start the session
                # again (HELLO, settings) through the reconnect path
                conn.mark_lost(f"firmware reset ({P.ResetCause.name(msg.reset_cause)})")
        if isinstance(msg, P.Nak):
            st.naks[msg.code] = st.naks.get(msg.code, 0) + 1
            st.last_nak = (msg.rejected_type, msg.code)
        if isinstance(msg, P.Pong):
            t0 = self._ping_sent.pop(msg.data, None)
            if t0 is not None:
                self._record_rtt(time.monotonic() - t0)
        entry = conn.pending.get(seq)
        if entry is not None:
            req_type, fut, _ = entry
            if self._answers(req_type, msg):
                del conn.pending[seq]
                if not fut.done():
                    fut.set_result(msg)
                return
        if isinstance(msg, P.Nak) and msg.rejected_type == P.SetTargets.TYPE:
            now = time.monotonic()
            if now - self._t_nak_log >= NAK_LOG_INTERVAL_S:
                self._t_nak_log = now
                log.warning("%s: setpoint rejected: %s%s", conn.port.name, msg.reason,
                            " (disabled or failsafe latched)" if msg.code == P.NakCode.STATE
                            else "")
            return
        if not isinstance(msg, P.Status):
            st.unexpected_frames += 1
            log.debug("%s: unexpected %s (seq %d)", conn.port.name, msg.NAME, seq)

    @staticmethod
    def _answers(req_type: int, msg: P.Message) -> bool:
        if isinstance(msg, P.Nak):
            return msg.rejected_type == req_type
        if isinstance(msg, P.Ack):
            return msg.acked_type == req_type
        cls = _REPLY_FOR.get(req_type)
        return cls is not None and isinstance(msg, cls)

    def _stamp_status(self) -> int:
        """A GET_STATUS stamp: the link clock in us (mod 2^32), remembered with the exact
        send time until its STATUS comes back."""
        now = self.clock.now()
        stamp = int(now * 1e6) & 0xFFFFFFFF
        while stamp in self._status_sent:
            stamp = (stamp + 1) & 0xFFFFFFFF
        if len(self._status_sent) >= MAX_STAMPS:
            self._status_sent.pop(next(iter(self._status_sent)))
        self._status_sent[stamp] = now
        return stamp

    def _boot_seen(self, conn: _Connection, boot_id: int, cause: int, where: str) -> bool:
        """Record the firmware's boot identity; True (and a log line naming the cause) when
        it is another boot than the one seen before."""
        st = self._stats
        new = st.boot_id is not None and boot_id != st.boot_id
        if new:
            st.firmware_resets += 1
            log.warning("%s: the firmware was reset (%s; boot id 0x%04x -> 0x%04x, seen in %s): "
                        "it is disabled, at its centre pulses, and needs HELLO and its "
                        "settings again", conn.port.name, P.ResetCause.name(cause), st.boot_id,
                        boot_id, where)
        st.boot_id, st.reset_cause, st.reset_cause_name = boot_id, cause, P.ResetCause.name(cause)
        return new

    def _record_rtt(self, rtt: float) -> None:
        st = self._stats
        st.rtt_last_s = rtt
        st.rtt_min_s = rtt if st.rtt_min_s is None else min(st.rtt_min_s, rtt)
        st.rtt_max_s = rtt if st.rtt_max_s is None else max(st.rtt_max_s, rtt)
        st.rtt_mean_s = rtt if st.rtt_mean_s is None else st.rtt_mean_s + (rtt - st.rtt_mean_s) / 8

    async def _open_and_setup(self) -> P.HelloReply:
        url, timeout = self.cfg.port, self.cfg.handshake_timeout_s
        loop = asyncio.get_running_loop()
        opening = loop.run_in_executor(None, self._opener, url, self.cfg.baud)
        try:
            port = await asyncio.shield(opening)
        except asyncio.CancelledError:
            # close() while the executor is still opening: close the port when it is open.
            opening.add_done_callback(lambda f: f.cancelled() or f.exception() or f.result().close())
            raise
        except LinkError as exc:
            self._stats.last_error = str(exc)
            raise
        conn = _Connection(self, port)
        try:
            hello = await self._handshake(conn, timeout)
            await self._setup(conn, hello)
        except BaseException as exc:
            conn.mark_lost("handshake failed")
            if isinstance(exc, LinkError):
                self._stats.last_error = str(exc)
            raise
        self._conn = conn
        self._hello = hello
        st = self._stats
        st.connected = True
        st.connects += 1
        st.protocol_version, st.fw_version = hello.protocol_version, hello.fw_version_str
        st.caps = hello.caps
        st.last_error = None
        self._boot_seen(conn, hello.boot_id, hello.reset_cause, "HELLO_REPLY")
        if hello.fw_version < PRESET_MIN_FW:
            log.warning("%s: firmware %s has no PRESET_PULSES: after a firmware reset, ENABLE "
                        "would start from the centre pulses (flash firmware %s or later)",
                        url, hello.fw_version_str, ".".join(map(str, PRESET_MIN_FW)))
        self._connected_evt.set()
        log.log(logging.WARNING if hello.failsafe else logging.INFO,
                "%s: firmware %s, protocol %d, boot id 0x%04x after %s, frame period %d ms%s%s",
                url, hello.fw_version_str, hello.protocol_version, hello.boot_id,
                hello.reset_cause_name, st.frame_period_ms or hello.period_ms,
                ", failsafe latched (clear_failsafe() to move again)" if hello.failsafe else "",
                ", enabled" if hello.enabled else "")
        return hello

    async def _handshake(self, conn: _Connection, timeout_s: float) -> P.HelloReply:
        deadline = time.monotonic() + timeout_s
        # A leading 0x00 ends any partial frame left in the firmware's buffer (PROTOCOL.md §1).
        try:
            conn.port.write(b"\x00")
        except OSError as exc:
            conn.mark_lost(f"write failed: {exc.strerror or exc}")
        # Every HELLO sent stays answerable until the handshake ends: a reply slower than the
        # retry period (a blocked USB endpoint, PROTOCOL.md §1; a slow simulator) still counts.
        sent: list[asyncio.Future] = []
        try:
            reply = await self._hello_reply(conn, deadline, sent)
        finally:
            for fut in sent:
                if not fut.done():
                    fut.cancel()
            for seq, (_, f, _) in list(conn.pending.items()):
                if f in sent:
                    del conn.pending[seq]
        if reply is not None:
            if isinstance(reply, P.Nak):
                raise LinkError(f"{conn.port.name}: firmware rejected HELLO: {reply.reason}")
            if reply.protocol_version != P.PROTOCOL_VERSION:
                raise LinkError(f"{conn.port.name}: firmware speaks protocol "
                                f"{reply.protocol_version}, host speaks {P.PROTOCOL_VERSION} "
                                f"(firmware {reply.fw_version_str}); flash the matching "
                                f"firmware (firmware/arduino)", fatal=True)
            if reply.servo_count != P.SERVO_COUNT:
                raise LinkError(f"{conn.port.name}: firmware drives {reply.servo_count} servos, "
                                f"expected {P.SERVO_COUNT}", fatal=True)
            return reply
        if conn.lost.is_set():
            raise LinkError(f"{conn.port.name}: {conn.lost_reason} during the handshake")
        heard = conn.decoder.bytes_in
        detail = (f" (received {heard} bytes but no valid frame: wrong device?)" if heard
                  else "")
        # The 1.0 formatting keeps "2.0 s" for the default; the message is one line.
        raise LinkError(f"no HELLO_REPLY from {conn.port.name} within {timeout_s:.1f} s — is "
                        f"the gimbal firmware flashed?{detail}")

    async def _hello_reply(self, conn: _Connection, deadline: float,
                           sent: list[asyncio.Future]) -> Optional[P.Message]:
        """The first reply to any HELLO of this handshake (one more sent every HELLO_RETRY_S),
        or None when the deadline (time.monotonic()) passes or the port is lost."""
        while (left := deadline - time.monotonic()) > 0 and not conn.lost.is_set():
            try:
                sent.append(conn.enqueue(P.Hello(P.PROTOCOL_VERSION), want_reply=True))
            except LinkError:
                return None
            done, _ = await asyncio.wait(sent, timeout=min(HELLO_RETRY_S, left),
                                         return_when=asyncio.FIRST_COMPLETED)
            for fut in done:
                if fut.exception() is None:
                    return fut.result()
            if done:                   # failed with the port (LinkError): lost
                return None
            self._stats.reply_timeouts += 1
        return None

    async def _setup(self, conn: _Connection, hello: P.HelloReply) -> None:
        action = P.FailsafeAction.BY_NAME[self.cfg.failsafe_action]
        # Both failsafe stages (PROTOCOL.md §5), pushed at every connect.
        await self._command(P.SetFailsafe(self.cfg.hold_ms, self.cfg.release_ms, action), conn)
        mismatches = []
        for i, (s, fw_cal) in enumerate(zip(self.servos, hello.calibrations)):
            want = calibration_from_config(s)
            if fw_cal == want:
                continue
            line = (f"servo {i} ({s.name}): firmware has {_describe_cal(fw_cal)}; config asks "
                    f"{_describe_cal(want)}")
            mismatches.append(line)
            log.warning("%s: calibration mismatch, sending the config's: %s", conn.port.name,
                        line)
            problems = want.problems()
            if problems:
                raise LinkError(f"servos[{i}] ({s.name}): calibration the firmware cannot take: "
                                f"{'; '.join(problems)}", fatal=True)
            caps = hello.caps.problems(want)
            if caps:
                # NAK 7 would follow: the firmware's compile-time caps are the last word
                raise LinkError(f"servos[{i}] ({s.name}): {'; '.join(caps)}: change "
                                f"servos[{i}].min_pulse_us / max_pulse_us / max_speed_deg_s, or "
                                f"build the firmware with other caps (firmware/arduino/README.md)",
                                fatal=True)
            await self._command(P.SetCalibration(i, want), conn)
        self._stats.calibration_mismatches = tuple(mismatches)
        # The servos' frame rate (serial.servos_frame_hz), from the next pulse on.
        period = frame_period_ms(self.cfg.servos_frame_hz)
        if hello.period_ms != period:
            log.info("%s: servo frame period %d ms -> %d ms (%.1f Hz)", conn.port.name,
                     hello.period_ms, period, 1000.0 / period)
            await self._command(P.SetFramePeriod(period), conn)
        self._stats.frame_period_ms = period

    async def _supervise(self) -> None:
        """Status polls and heartbeats while up; reconnect with back-off when the link drops."""
        backoff = self.cfg.reconnect_backoff_min_s
        while not self._closing:
            conn = self._conn
            if conn is not None and not conn.lost.is_set():
                await self._keep_alive(conn)
                if self._closing:
                    return
                self._stats.connected = False
                self._stats.disconnects += 1
                self._stats.last_error = conn.lost_reason
                self._connected_evt.clear()
                log.warning("%s: link lost: %s; reconnecting", conn.port.name, conn.lost_reason)
                backoff = self.cfg.reconnect_backoff_min_s
            await self.clock.sleep(backoff)
            try:
                await self._open_and_setup()
            except LinkError as exc:
                if exc.fatal:
                    self.fatal_error = exc
                    log.error("%s", exc)
                    return
                log.info("reconnect to %s failed: %s (next try in %.1f s)", self.cfg.port, exc,
                         min(backoff * 2, self.cfg.reconnect_backoff_max_s))
                backoff = min(backoff * 2, self.cfg.reconnect_backoff_max_s)

    async def _keep_alive(self, conn: _Connection) -> None:
        cfg = self.cfg
        silence_limit = max(RX_SILENCE_MIN_S, 2.5 * cfg.status_interval_s,
                            4 * cfg.heartbeat_interval_s)
        t_status = -math.inf
        while not conn.lost.is_set():
            now = self.clock.now()
            if now - conn.t_last_rx > silence_limit:
                conn.mark_lost(f"no frame from the firmware for {silence_limit:.1f} s")
                break
            try:
                if now - t_status >= cfg.status_interval_s:
                    t_status = now
                    self._fire(conn, P.GetStatus())
                if now - conn.t_last_tx >= cfg.heartbeat_interval_s:
                    self._ping_counter = (self._ping_counter + 1) & 0xFFFFFFFF
                    data = struct.pack("<I", self._ping_counter)
                    self._ping_sent = {k: v for k, v in self._ping_sent.items()
                                       if now - v < 10 * REPLY_TIMEOUT_S}
                    self._ping_sent[data] = now
                    self._stats.pings_sent += 1
                    self._fire(conn, P.Ping(data))
            except LinkError:
                pass
            wake = min(t_status + cfg.status_interval_s, conn.t_last_tx + cfg.heartbeat_interval_s)
            await _wait_event(conn.lost, self.clock, max(0.001, wake - self.clock.now()))

    def _fire(self, conn: _Connection, msg: P.Message) -> None:
        """Send a request whose reply is handled by _on_message; count a missing reply."""
        fut = conn.enqueue(msg, want_reply=True)
        loop = asyncio.get_running_loop()

        def expire() -> None:
            if not fut.done():
                self._stats.reply_timeouts += 1
                fut.cancel()
                for seq, (_, f, _) in list(conn.pending.items()):
                    if f is fut:
                        del conn.pending[seq]
        handle = loop.call_later(self.reply_timeout_s, expire)
        fut.add_done_callback(lambda f: (handle.cancel(), f.cancelled() or f.exception()))
