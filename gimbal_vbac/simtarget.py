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
import dataclasses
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

FW_VERSION = (0, 1, 0)          # firmware version the shared vectors pin (PROTOCOL.md §8)
PERIOD_MS = 20                  # servo frame: Timer1 overflow every 20 ms (PROTOCOL.md §5)
EEPROM_SIZE = 1024              # ATmega32U4 EEPROM
EEPROM_MAGIC = 0x4756           # 'GV' as u16, little-endian on the wire/in EEPROM: 56 47
EEPROM_RECORD_VERSION = 1
EEPROM_PAYLOAD_LEN = 3 * 9 + 3  # three calibrations + timeout_ms:u16 + action:u8
EEPROM_RECORD_LEN = 3 + EEPROM_PAYLOAD_LEN + 2
TIMEOUT_MS_RANGE = (20, 60000)
DEFAULT_TIMEOUT_MS = 250
U16_MAX = 0xFFFF


@dataclass(frozen=True)
class FirmwareCounters:
    crc_errors: int = 0
    framing_errors: int = 0
    dropped: int = 0
    out_of_order: int = 0


def encode_eeprom_record(calibrations: tuple[ServoCalibration, ...], timeout_ms: int,
                         action: int) -> bytes:
    """The SAVE_CALIBRATION record: magic, version, payload, CRC (PROTOCOL.md §4)."""
    head = struct.pack("<HB", EEPROM_MAGIC, EEPROM_RECORD_VERSION)
    payload = b"".join(c.pack() for c in calibrations) + struct.pack("<HB", timeout_ms, action)
    body = head + payload
    return body + struct.pack("<H", P.crc16_ccitt_false(body))


def _decode_eeprom_record(image: bytes) -> Optional[tuple[tuple[ServoCalibration, ...], int, int]]:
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
    timeout_ms, action = struct.unpack_from("<HB", rec, 3 + 27)
    if any(c.problems() for c in cals) or not _valid_failsafe(timeout_ms, action):
        return None
    return cals, timeout_ms, action


def _valid_failsafe(timeout_ms: int, action: int) -> bool:
    return TIMEOUT_MS_RANGE[0] <= timeout_ms <= TIMEOUT_MS_RANGE[1] and action in (0, 1, 2)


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
            self.timeout_ms, self.failsafe_action = DEFAULT_TIMEOUT_MS, P.FailsafeAction.HOLD
            self.calibration_from_eeprom = False
        else:
            cals, self.timeout_ms, self.failsafe_action = rec
            self.calibrations = list(cals)
            self.calibration_from_eeprom = True
        self._pulses = [c.centre_ticks for c in self.calibrations]
        self._targets = list(self._pulses)
        self._at_limit = [False, False, False]
        self._max_step = 0
        self.enabled = False
        self.failsafe = False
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
            (P.STATUS_CAL_EEPROM if self.calibration_from_eeprom else 0)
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
                            self.timeout_ms, self.failsafe_action, tuple(self.calibrations))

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
        if self.enabled and not self.failsafe and \
                self.now_ms - self._last_valid_ms >= self.timeout_ms:
            self.failsafe = True
            self._active_action = self.failsafe_action
            if self.failsafe_action == P.FailsafeAction.HOME:
                self._set_targets([c.centre_ticks for c in self.calibrations])
            else:
                self._set_targets(self._pulses)
                if self.failsafe_action == P.FailsafeAction.RELEASE:
                    self.enabled = False

    def _period_update(self) -> None:
        if not self.enabled:
            return
        for i, cal in enumerate(self.calibrations):
            step = max(1, cal.max_speed_ticks_s * PERIOD_MS // 1000)
            if self.failsafe and self._active_action == P.FailsafeAction.HOME:
                step = max(1, step // 4)
            if self._max_step > 0:
                step = min(step, self._max_step)
            d = self._targets[i] - self._pulses[i]
            self._pulses[i] += _clamp(d, -step, step)

    def _set_targets(self, targets) -> None:
        """Targets from anything but SET_TARGETS: no at-limit, no per-setpoint max_step."""
        self._targets = list(targets)
        self._at_limit = [False, False, False]
        self._max_step = 0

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
            for i, (cal, off) in enumerate(zip(self.calibrations, msg.offsets_ticks)):
                raw = cal.centre_ticks + cal.direction * off
                self._targets[i] = _clamp(raw, cal.min_ticks, cal.max_ticks)
                self._at_limit[i] = self._targets[i] != raw
            self._max_step = msg.max_step_ticks or 0
            return b""
        if isinstance(msg, P.Enable):
            if self.failsafe:
                return nak(NakCode.STATE)
            self.enabled = True
            self._set_targets(self._pulses)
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
            self._pulses[i] = _clamp(self._pulses[i], cal.min_ticks, cal.max_ticks)
            clamped = _clamp(self._targets[i], cal.min_ticks, cal.max_ticks)
            if clamped != self._targets[i]:
                self._targets[i] = clamped
                self._at_limit[i] = True
            return ack()
        if isinstance(msg, P.SaveCalibration):
            rec = encode_eeprom_record(tuple(self.calibrations), self.timeout_ms,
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
            self._set_targets(self._pulses)
            return ack()
        if isinstance(msg, P.SetFailsafe):
            if not _valid_failsafe(msg.timeout_ms, msg.action):
                return nak(NakCode.VALUE)
            self.timeout_ms, self.failsafe_action = msg.timeout_ms, msg.action
            return ack()
        return nak(NakCode.UNKNOWN_TYPE)   # pragma: no cover - every host type is handled above
