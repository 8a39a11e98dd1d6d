"""Simulated gimbal firmware: the reference execution model of PROTOCOL.md §8, and runners.

:class:`SimulatedFirmware` is pure and deterministic: a function of the bytes it receives and
of an integer millisecond clock that the caller advances. It is the implementation the
shared byte vectors (tests/vectors/protocol_vectors.json) are generated from, and the
firmware model the closed-loop simulator drives in virtual time::

    fw = SimulatedFirmware()
    fw.advance_to(t_ms)            # run the 20 ms servo periods and the failsafe check
    reply = fw.receive(wire_bytes) # process host bytes at the current time
    fw.pulses_ticks, fw.pulses_us, fw.enabled, fw.failsafe, fw.counters

Runners expose it in real time (wall clock) on a file descriptor: :class:`SimTargetRunner`
serves one fd (a pty master, a socket), driven by a blocking loop in a thread
(:meth:`SimTargetRunner.start_thread`) or by asyncio (:meth:`SimTargetRunner.run`).
:class:`PtySimTarget` opens a pty pair and prints/returns the slave path;
``gimbal-vbac sim-target`` (:func:`add_cli`) runs one on a pty or a socket:// server.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import selectors
import socket
import struct
import sys
import threading
import time
import tty
from dataclasses import dataclass
from typing import Callable, Optional

from . import protocol as P
from .protocol import NakCode, ServoCalibration

__all__ = ["SimulatedFirmware", "FirmwareCounters", "SimTargetRunner", "PtySimTarget",
           "EEPROM_SIZE", "FW_VERSION", "PERIOD_MS", "encode_eeprom_record", "add_cli"]

FW_VERSION = (0, 2, 0)          # firmware version the shared vectors pin (PROTOCOL.md §8)
PERIOD_MS = 20                  # servo frame: Timer1 overflow every 20 ms (PROTOCOL.md §5)
RATE_CAP_MS = 60                # setpoint extrapolation stops 60 ms after it arrived (§4)
EEPROM_SIZE = 1024              # ATmega32U4 EEPROM
EEPROM_MAGIC = 0x4756           # 'GV' as u16, little-endian on the wire/in EEPROM: 56 47
EEPROM_RECORD_VERSION = 2      # v2: hold_ms, release_ms, action (two-stage failsafe)
EEPROM_PAYLOAD_LEN = 3 * 9 + 5  # three calibrations + hold_ms:u16 release_ms:u16 action:u8
EEPROM_RECORD_LEN = 3 + EEPROM_PAYLOAD_LEN + 2
TIMEOUT_MS_RANGE = (20, 60000)  # both hold_ms and release_ms; release_ms >= hold_ms
DEFAULT_HOLD_MS = 250
DEFAULT_RELEASE_MS = 3000
U16_MAX = 0xFFFF


@dataclass(frozen=True)
class FirmwareCounters:
    crc_errors: int = 0
    framing_errors: int = 0
    dropped: int = 0
    out_of_order: int = 0


def encode_eeprom_record(calibrations: tuple[ServoCalibration, ...], hold_ms: int,
                         release_ms: int, action: int) -> bytes:
    """The SAVE_CALIBRATION record: magic, version, payload, CRC (PROTOCOL.md §4)."""
    head = struct.pack("<HB", EEPROM_MAGIC, EEPROM_RECORD_VERSION)
    payload = b"".join(c.pack() for c in calibrations) + \
        struct.pack("<HHB", hold_ms, release_ms, action)
    body = head + payload
    return body + struct.pack("<H", P.crc16_ccitt_false(body))


def _decode_eeprom_record(image: bytes) -> Optional[tuple[tuple[ServoCalibration, ...], int, int,
                                                          int]]:
    rec = bytes(image[:EEPROM_RECORD_LEN])
    if len(rec) < EEPROM_RECORD_LEN:
        return None
    magic, version = struct.unpack_from("<HB", rec)
    if magic != EEPROM_MAGIC or version != EEPROM_RECORD_VERSION:
        return None
    crc = struct.unpack_from("<H", rec, EEPROM_RECORD_LEN - 2)[0]
    if crc != P.crc16_ccitt_false(rec[:-2]):
        return None
    cals = tuple(ServoCalibration.unpack_from(rec, 3 + 9 * i) for i in range(3))
    hold_ms, release_ms, action = struct.unpack_from("<HHB", rec, 3 + 27)
    if any(c.problems() for c in cals) or not _valid_failsafe(hold_ms, release_ms, action):
        return None
    return cals, hold_ms, release_ms, action


def _valid_failsafe(hold_ms: int, release_ms: int, action: int) -> bool:
    return TIMEOUT_MS_RANGE[0] <= hold_ms <= release_ms <= TIMEOUT_MS_RANGE[1] and \
        action in (0, 1, 2)


def _clamp(x: int, lo: int, hi: int) -> int:
    return lo if x < lo else hi if x > hi else x


class SimulatedFirmware:
    """The firmware's protocol and servo state machine, per PROTOCOL.md §8.

    ``eeprom``: initial EEPROM image (shorter images are padded with 0xFF, the erased value);
    None means erased. The EEPROM survives :meth:`reset`; everything else does not.
    """

    protocol_version = P.PROTOCOL_VERSION
    fw_version = FW_VERSION

    def __init__(self, eeprom: bytes | None = None):
        self.eeprom = bytearray(b"\xff" * EEPROM_SIZE)
        if eeprom is not None:
            if len(eeprom) > EEPROM_SIZE:
                raise ValueError(f"EEPROM image of {len(eeprom)} bytes, expected at most "
                                 f"{EEPROM_SIZE}")
            self.eeprom[:len(eeprom)] = eeprom
        self.reset()

    # ---- state ------------------------------------------------------------------------------

    def reset(self) -> None:
        """Power-on/watchdog reset: clock 0, disabled, centre pulses; the EEPROM is kept."""
        self.now_ms = 0
        self._periods_run = 0
        self._decoder = P.FrameDecoder()
        rec = _decode_eeprom_record(self.eeprom)
        if rec is None:
            self.calibrations = [P.DEFAULT_CALIBRATION] * 3
            self.hold_ms, self.release_ms = DEFAULT_HOLD_MS, DEFAULT_RELEASE_MS
            self.failsafe_action = P.FailsafeAction.HOLD
            self.calibration_from_eeprom = False
        else:
            cals, self.hold_ms, self.release_ms, self.failsafe_action = rec
            self.calibrations = list(cals)
            self.calibration_from_eeprom = True
        self._pulses = [c.centre_ticks for c in self.calibrations]
        self._targets = list(self._pulses)
        self._at_limit = [False, False, False]
        self._max_step = 0
        self._setpoint: Optional[tuple[tuple[int, ...], tuple[int, ...], int]] = None
        self.enabled = False
        self.failsafe = False
        # the failsafe action applied at stage 2 (release_ms of silence); None before
        self._active_action: Optional[int] = None
        self._last_seq: Optional[int] = None
        self._version_ok = True
        self._last_valid_ms = 0
        self._dropped = 0
        self._out_of_order = 0
        self._crc_base = 0
        self._framing_base = 0

    @property
    def pulses_ticks(self) -> tuple[int, int, int]:
        """Commanded pulse widths (ticks of 0.5 us), what Timer1 outputs while enabled."""
        return tuple(self._pulses)

    @property
    def pulses_us(self) -> tuple[float, float, float]:
        return tuple(p / P.TICKS_PER_US for p in self._pulses)

    @property
    def targets_ticks(self) -> tuple[int, int, int]:
        return tuple(self._targets)

    @property
    def at_limit(self) -> tuple[bool, bool, bool]:
        return tuple(self._at_limit)

    @property
    def version_ok(self) -> bool:
        """False after a HELLO with a foreign protocol version (motion commands get NAK 5)."""
        return self._version_ok

    @property
    def counters(self) -> FirmwareCounters:
        return FirmwareCounters(min(self._decoder.crc_errors, U16_MAX),
                                min(self._decoder.framing_errors, U16_MAX),
                                min(self._dropped, U16_MAX), min(self._out_of_order, U16_MAX))

    def status(self) -> P.Status:
        """The STATUS message the firmware would send now."""
        flags = (P.STATUS_ENABLED if self.enabled else 0) | \
            (P.STATUS_FAILSAFE if self.failsafe else 0) | \
            (P.STATUS_CAL_EEPROM if self.calibration_from_eeprom else 0) | \
            (P.STATUS_FAILSAFE_ACTION if self._active_action is not None else 0)
        for i, lim in enumerate(self._at_limit):
            if lim:
                flags |= 1 << (P.STATUS_AT_LIMIT_SHIFT + i)
        c = self.counters
        return P.Status(self.pulses_ticks, flags, c.crc_errors, c.framing_errors, c.dropped,
                        c.out_of_order, self.now_ms & 0xFFFFFFFF)

    def hello_reply(self) -> P.HelloReply:
        flags = (P.HELLO_ENABLED if self.enabled else 0) | \
            (P.HELLO_FAILSAFE if self.failsafe else 0) | \
            (P.HELLO_CAL_EEPROM if self.calibration_from_eeprom else 0)
        return P.HelloReply(self.protocol_version, self.fw_version, P.SERVO_COUNT, flags,
                            self.hold_ms, self.release_ms, self.failsafe_action,
                            tuple(self.calibrations))

    # ---- time -------------------------------------------------------------------------------

    def advance_to(self, t_ms: int) -> None:
        """Advance the clock to ``t_ms``: each period end 20k <= t runs (failsafe check at 20k,
        pulse update), then the failsafe check at ``t_ms``. The clock never goes back."""
        if t_ms < self.now_ms:
            raise ValueError(f"clock cannot go back: now {self.now_ms} ms, asked {t_ms} ms")
        while (self._periods_run + 1) * PERIOD_MS <= t_ms:
            self._periods_run += 1
            self.now_ms = self._periods_run * PERIOD_MS
            self._failsafe_check()
            self._period_update()
        self.now_ms = t_ms
        self._failsafe_check()

    def _failsafe_check(self) -> None:
        """Two stages (PROTOCOL.md §5): hold_ms of silence latches the failsafe and holds;
        release_ms of silence applies the configured action. Armed only while enabled."""
        if not self.enabled:
            return
        silence = self.now_ms - self._last_valid_ms
        if not self.failsafe and silence >= self.hold_ms:
            self.failsafe = True
            self._set_targets(self._held_targets())
        if self.failsafe and self._active_action is None and silence >= self.release_ms:
            self._active_action = self.failsafe_action
            if self.failsafe_action == P.FailsafeAction.HOME:
                self._set_targets([c.centre_ticks for c in self.calibrations])
            elif self.failsafe_action == P.FailsafeAction.RELEASE:
                self._set_targets(self._held_targets())
                self.enabled = False

    def _period_update(self) -> None:
        if not self.enabled:
            return
        if self._setpoint is not None:
            offsets, rates, t_rx = self._setpoint
            self._apply_setpoint(offsets, rates, min(self.now_ms - t_rx, RATE_CAP_MS))
        for i, cal in enumerate(self.calibrations):
            step = max(1, cal.max_speed_ticks_s * PERIOD_MS // 1000)
            if self.failsafe and self._active_action == P.FailsafeAction.HOME:
                step = max(1, step // 4)
            if self._max_step > 0:
                step = min(step, self._max_step)
            d = self._targets[i] - self._pulses[i]
            self._pulses[i] += _clamp(d, -step, step)

    def _held_targets(self) -> list[int]:
        """Targets that hold the servos where they are: the commanded pulses, clamped into the
        calibration range (a pulse may lie outside it after SET_CALIBRATION, PROTOCOL.md §8)."""
        return [_clamp(p, c.min_ticks, c.max_ticks) for p, c in zip(self._pulses, self.calibrations)]

    def _set_targets(self, targets) -> None:
        """Targets from anything but SET_TARGETS: no at-limit, no max_step, no rate."""
        self._targets = list(targets)
        self._at_limit = [False, False, False]
        self._max_step = 0
        self._setpoint = None

    def _apply_setpoint(self, offsets, rates, dt_ms: int) -> None:
        """target = clamp(centre + direction * (offset + trunc(rate * dt / 1000)))."""
        for i, cal in enumerate(self.calibrations):
            x = rates[i] * dt_ms
            o = offsets[i] + (x // 1000 if x >= 0 else -(-x // 1000))   # C: towards zero
            raw = cal.centre_ticks + cal.direction * o
            self._targets[i] = _clamp(raw, cal.min_ticks, cal.max_ticks)
            self._at_limit[i] = self._targets[i] != raw

    # ---- bytes ------------------------------------------------------------------------------

    def receive(self, data: bytes) -> bytes:
        """Process host bytes at the current time; return every byte emitted in reply."""
        out = bytearray()
        for item in self._decoder.feed(data):
            if isinstance(item, P.Frame):
                out += self._handle(item)
        return bytes(out)

    def _track_seq(self, frame: P.Frame) -> bool:
        """Sequence tracking of PROTOCOL.md §2; True when the frame is in order."""
        last, self._last_seq = self._last_seq, frame.seq
        if frame.type == P.Hello.TYPE or last is None:
            return True
        d = (frame.seq - last) % 256
        if d == 1:
            return True
        if 2 <= d <= 128:
            self._dropped += d - 1
            return True
        self._out_of_order += 1
        # A stale frame must not move the reference back: later in-order frames are compared
        # with the newest sequence number seen.
        self._last_seq = last
        return False

    def _handle(self, frame: P.Frame) -> bytes:
        self._last_valid_ms = self.now_ms
        in_order = self._track_seq(frame)
        t, seq, pl = frame.type, frame.seq, frame.payload

        def reply(msg: P.Message) -> bytes:
            return P.encode_frame(msg, seq)

        def nak(code: int) -> bytes:
            return reply(P.Nak(t, code))

        def ack() -> bytes:
            return reply(P.Ack(t))

        cls = P.message_class(t)
        if cls is None or t >= 0x80:
            return nak(NakCode.UNKNOWN_TYPE)
        if t in (P.SetTargets.TYPE, P.Enable.TYPE, P.Home.TYPE) and not self._version_ok:
            return nak(NakCode.VERSION)
        try:
            msg = cls.from_payload(pl)
        except P.ProtocolError:
            return nak(NakCode.LENGTH)

        if isinstance(msg, P.Hello):
            self._version_ok = msg.protocol_version == self.protocol_version
            return reply(self.hello_reply())
        if isinstance(msg, P.SetTargets):
            if not self.enabled or self.failsafe:
                return nak(NakCode.STATE)
            if not in_order:
                return b""          # stale setpoint: ignored (counted as out of order)
            rates = msg.rates_ticks_s or (0, 0, 0)
            self._setpoint = (msg.offsets_ticks, rates, self.now_ms)
            self._apply_setpoint(msg.offsets_ticks, rates, 0)
            self._max_step = msg.max_step_ticks or 0
            return b""
        if isinstance(msg, P.Enable):
            if self.failsafe:
                return nak(NakCode.STATE)
            self.enabled = True
            self._set_targets(self._held_targets())
            return ack()
        if isinstance(msg, P.Disable):
            self.enabled = False
            return ack()
        if isinstance(msg, P.Home):
            if not self.enabled or self.failsafe:
                return nak(NakCode.STATE)
            self._set_targets([c.centre_ticks for c in self.calibrations])
            return ack()
        if isinstance(msg, P.SetCalibration):
            if msg.servo >= P.SERVO_COUNT or msg.calibration.problems():
                return nak(NakCode.VALUE)
            i, cal = msg.servo, msg.calibration
            self.calibrations[i] = cal
            # Only the target is clamped: the commanded pulse moves into the new range
            # through the slew limiter (never a jump, PROTOCOL.md §4).
            clamped = _clamp(self._targets[i], cal.min_ticks, cal.max_ticks)
            if clamped != self._targets[i]:
                self._targets[i] = clamped
                self._at_limit[i] = True
            return ack()
        if isinstance(msg, P.SaveCalibration):
            rec = encode_eeprom_record(tuple(self.calibrations), self.hold_ms, self.release_ms,
                                       self.failsafe_action)
            self.eeprom[:len(rec)] = rec
            if bytes(self.eeprom[:len(rec)]) != rec:   # read-back check, as the firmware does
                return nak(NakCode.EEPROM)
            self.calibration_from_eeprom = True
            return ack()
        if isinstance(msg, P.GetStatus):
            return reply(self.status())
        if isinstance(msg, P.Ping):
            return reply(P.Pong(msg.data))
        if isinstance(msg, P.ClearFailsafe):
            self.failsafe = False
            self._active_action = None
            self._set_targets(self._held_targets())
            return ack()
        if isinstance(msg, P.SetFailsafe):
            if not _valid_failsafe(msg.hold_ms, msg.release_ms, msg.action):
                return nak(NakCode.VALUE)
            self.hold_ms, self.release_ms = msg.hold_ms, msg.release_ms
            self.failsafe_action = msg.action
            return ack()
        return nak(NakCode.UNKNOWN_TYPE)   # pragma: no cover - every host type is handled above


# --------------------------------------------------------------------------------------------
# Real-time runners: the simulated firmware behind a file descriptor, on the wall clock
# --------------------------------------------------------------------------------------------

READ_CHUNK = 4096
# The firmware's main loop polls USB/UART continuously; the runner wakes at least once per servo
# period so that period updates and the failsafe check happen even when the host is silent.
MAX_SLEEP_S = PERIOD_MS / 1000.0


class SimTargetRunner:
    """Serve a :class:`SimulatedFirmware` on ``fd`` (a pty master, a socket) in real time.

    The firmware clock is the wall clock (``clock``, seconds) since the runner was made, in
    whole milliseconds. Drive it with :meth:`run_blocking` (in this thread),
    :meth:`start_thread` / :meth:`stop` (a daemon thread) or ``await run()`` (asyncio).
    ``lock`` guards the firmware; hold it to read a consistent state from another thread.
    ``trace``: optional callable(direction, bytes) for logging ('rx' host->fw, 'tx' fw->host).
    ``stop_event``: a shared event that stops the runner (default: its own). ``epoch``: the
    ``clock`` value at firmware time 0 (default: now minus the firmware's clock), so that
    successive runners on one firmware share a clock that keeps running in between.
    """

    def __init__(self, fd: int, firmware: SimulatedFirmware | None = None, *,
                 clock: Callable[[], float] = time.monotonic,
                 trace: Callable[[str, bytes], None] | None = None,
                 stop_event: threading.Event | None = None, epoch: float | None = None):
        self.fd = fd
        self.firmware = firmware if firmware is not None else SimulatedFirmware()
        self.clock = clock
        self.trace = trace
        self.lock = threading.RLock()
        self._t0 = epoch if epoch is not None else clock() - self.firmware.now_ms / 1000.0
        self._stop = stop_event if stop_event is not None else threading.Event()
        self._thread: threading.Thread | None = None
        self.tx_dropped_bytes = 0     # replies lost because the host did not read (full buffer)
        self.peer_closed = False
        os.set_blocking(fd, False)

    def now_ms(self) -> int:
        return max(self.firmware.now_ms, int((self.clock() - self._t0) * 1000.0))

    def service(self, data: bytes = b"") -> bytes:
        """Advance the firmware to now, feed ``data``, return (and send) its reply bytes."""
        with self.lock:
            self.firmware.advance_to(self.now_ms())
            out = self.firmware.receive(data) if data else b""
        if data and self.trace:
            self.trace("rx", data)
        if out:
            self._send(out)
        return out

    def _send(self, out: bytes) -> None:
        if self.trace:
            self.trace("tx", out)
        view = memoryview(out)
        while view:
            try:
                n = os.write(self.fd, view)
            except BlockingIOError:
                # Like the 32U4 when the host stops reading: the reply is lost, nothing blocks.
                self.tx_dropped_bytes += len(view)
                return
            except OSError:
                self.peer_closed = True
                return
            view = view[n:]

    def _read(self) -> bytes | None:
        """Available bytes; b'' when none; None when the peer has gone (EOF)."""
        try:
            data = os.read(self.fd, READ_CHUNK)
        except BlockingIOError:
            return b""
        except OSError:
            return None
        return data if data else None

    def _sleep_s(self) -> float:
        to_next = PERIOD_MS - self.now_ms() % PERIOD_MS
        return min(MAX_SLEEP_S, max(0.001, to_next / 1000.0))

    # ---- drivers ----------------------------------------------------------------------------

    def run_blocking(self) -> None:
        """Serve until :meth:`stop` or until the peer closes the fd."""
        sel = selectors.DefaultSelector()
        sel.register(self.fd, selectors.EVENT_READ)
        try:
            while not self._stop.is_set():
                data = b""
                if sel.select(self._sleep_s()):
                    data = self._read()
                    if data is None:
                        self.peer_closed = True
                        return
                self.service(data)
                if self.peer_closed:
                    return
        finally:
            sel.close()

    def start_thread(self) -> "SimTargetRunner":
        self._thread = threading.Thread(target=self.run_blocking, name="sim-target", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None

    async def run(self) -> None:
        """asyncio driver: serve in the running loop until :meth:`stop` or EOF."""
        loop = asyncio.get_running_loop()
        readable = asyncio.Event()
        loop.add_reader(self.fd, readable.set)
        try:
            while not self._stop.is_set():
                try:
                    await asyncio.wait_for(readable.wait(), self._sleep_s())
                except asyncio.TimeoutError:
                    pass
                data = b""
                if readable.is_set():
                    readable.clear()
                    data = self._read()
                    if data is None:
                        self.peer_closed = True
                        return
                self.service(data)
                if self.peer_closed:
                    return
        finally:
            loop.remove_reader(self.fd)


class PtySimTarget:
    """The simulated firmware behind a pseudo-terminal; open :attr:`path` like a serial port.

    ``start()`` serves from a thread; ``async with PtySimTarget() as t`` serves from the running
    event loop. ``close()`` removes the pty (the device vanishes, as on a USB unplug). The pty's
    slave end is held open so the target survives the host closing and reopening the path.
    """

    def __init__(self, firmware: SimulatedFirmware | None = None, *,
                 trace: Callable[[str, bytes], None] | None = None,
                 stop_event: threading.Event | None = None):
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)               # no echo, no line editing, 8-bit clean
        self.path = os.ttyname(self._slave_fd)
        self.runner = SimTargetRunner(self.master_fd, firmware, trace=trace,
                                      stop_event=stop_event)
        self._task: asyncio.Task | None = None
        self._closed = False

    @property
    def firmware(self) -> SimulatedFirmware:
        return self.runner.firmware

    def start(self) -> "PtySimTarget":
        self.runner.start_thread()
        return self

    async def __aenter__(self) -> "PtySimTarget":
        self._task = asyncio.get_running_loop().create_task(self.runner.run())
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        self.runner.stop()
        if self._task is not None:
            try:
                await asyncio.wait_for(self._task, 1.0)
            except (asyncio.TimeoutError, asyncio.CancelledError):
                self._task.cancel()
            self._task = None
        self.close()

    def __enter__(self) -> "PtySimTarget":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.runner.stop()
        for fd in (self.master_fd, self._slave_fd):
            try:
                os.close(fd)
            except OSError:
                pass


# --------------------------------------------------------------------------------------------
# CLI: gimbal-vbac sim-target
# --------------------------------------------------------------------------------------------

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


def _parse_host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--socket: expected HOST:PORT (e.g. 127.0.0.1:5760), got {text!r}")
    return host or "127.0.0.1", int(port)


def _make_tracer(enabled: bool) -> Callable[[str, bytes], None] | None:
    if not enabled:
        return None
    decoders = {"rx": P.FrameDecoder(), "tx": P.FrameDecoder()}

    def trace(direction: str, data: bytes) -> None:
        for item in decoders[direction].feed(data):
            if isinstance(item, P.Frame):
                try:
                    text = repr(P.decode_message(item))
                except P.ProtocolError as exc:
                    text = f"{P.type_name(item.type)} ({exc})"
                print(f"{'host>fw' if direction == 'rx' else 'fw>host'} #{item.seq} {text}",
                      file=sys.stderr, flush=True)
            else:
                print(f"{direction}: {item.kind} error: {item.reason}", file=sys.stderr,
                      flush=True)
    return trace


def _load_eeprom(path: str | None) -> bytes | None:
    if not path or not os.path.exists(path):
        return None
    data = open(path, "rb").read()
    if len(data) > EEPROM_SIZE:
        raise ValueError(f"--eeprom: {path} has {len(data)} bytes, expected at most {EEPROM_SIZE}")
    return data


def _serve_socket(fw: SimulatedFirmware, host: str, port: int, trace, stop: threading.Event) -> None:
    srv = socket.create_server((host, port), reuse_port=False)
    srv.settimeout(0.2)
    print(f"socket://{host}:{srv.getsockname()[1]}", flush=True)
    epoch = time.monotonic() - fw.now_ms / 1000.0   # the board stays powered between clients
    try:
        while not stop.is_set():
            try:
                conn, addr = srv.accept()
            except socket.timeout:
                continue
            print(f"sim-target: host connected from {addr[0]}:{addr[1]}", file=sys.stderr,
                  flush=True)
            with conn:
                SimTargetRunner(conn.fileno(), fw, trace=trace, stop_event=stop,
                                epoch=epoch).run_blocking()
            print("sim-target: host disconnected", file=sys.stderr, flush=True)
    finally:
        srv.close()


def _cmd_sim_target(args: argparse.Namespace) -> int:
    import signal

    try:
        eeprom = _load_eeprom(args.eeprom)
        addr = _parse_host_port(args.socket) if args.socket else None
    except (ValueError, OSError) as exc:
        print(f"gimbal-vbac sim-target: {exc}", file=sys.stderr)
        return EXIT_USAGE
    fw = SimulatedFirmware(eeprom)
    trace = _make_tracer(args.verbose)
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    link_made = False
    try:
        if addr is not None:
            try:
                _serve_socket(fw, addr[0], addr[1], trace, stop)
            except OSError as exc:
                print(f"gimbal-vbac sim-target: cannot listen on {addr[0]}:{addr[1]}: "
                      f"{exc.strerror or exc}", file=sys.stderr)
                return EXIT_FAILURE
        else:
            target = PtySimTarget(fw, trace=trace, stop_event=stop)
            if args.link:
                try:
                    if os.path.islink(args.link):
                        os.unlink(args.link)
                    os.symlink(target.path, args.link)
                    link_made = True
                except OSError as exc:
                    target.close()
                    print(f"gimbal-vbac sim-target: cannot create link {args.link}: "
                          f"{exc.strerror or exc}", file=sys.stderr)
                    return EXIT_USAGE
            print(args.link if args.link else target.path, flush=True)
            print(f"sim-target: simulated firmware {'.'.join(map(str, FW_VERSION))} on "
                  f"{target.path}; set serial.port to the path above; Ctrl-C stops",
                  file=sys.stderr, flush=True)
            try:
                target.runner.run_blocking()
            finally:
                target.close()
    finally:
        if link_made:
            try:
                os.unlink(args.link)
            except OSError:
                pass
        if args.eeprom:
            try:
                with open(args.eeprom, "wb") as f:
                    f.write(bytes(fw.eeprom))
            except OSError as exc:
                print(f"gimbal-vbac sim-target: cannot save EEPROM to {args.eeprom}: "
                      f"{exc.strerror or exc}", file=sys.stderr)
                return EXIT_FAILURE
    return EXIT_OK


def add_cli(subparsers) -> argparse.ArgumentParser:
    """Register ``sim-target`` on an argparse subparsers object (wired in by cli.py)."""
    p = subparsers.add_parser(
        "sim-target", help="run the simulated gimbal firmware on a pty (or a socket)",
        description="Simulated gimbal firmware (PROTOCOL.md) on the wall clock. Prints the pty "
                    "path (or socket:// URL) to use as serial.port, then serves until Ctrl-C.")
    p.add_argument("--socket", metavar="HOST:PORT",
                   help="listen on TCP instead of a pty (connect with socket://HOST:PORT)")
    p.add_argument("--link", metavar="PATH",
                   help="also create a symlink PATH -> the pty (a stable serial.port)")
    p.add_argument("--eeprom", metavar="FILE",
                   help="EEPROM image loaded at start and written back on exit")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="print every decoded frame to stderr")
    p.set_defaults(func=_cmd_sim_target)
    return p


def main(argv: list[str] | None = None) -> int:
    """``python -m gimbal_vbac.simtarget``: the same command without the main CLI."""
    parser = argparse.ArgumentParser(prog="gimbal-vbac")
    add_cli(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["sim-target", *(sys.argv[1:] if argv is None else argv)])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
