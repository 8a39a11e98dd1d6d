"""Simulated gimbal firmware: the reference execution model of PROTOCOL.md §8 (pure).

:class:`SimulatedFirmware` is pure and deterministic: a function of the bytes it receives and
of an integer millisecond clock that the caller advances. It is the implementation the
shared byte vectors (tests/vectors/protocol_vectors.json) are generated from, and the
firmware model the closed-loop simulator drives in virtual time::

    fw = SimulatedFirmware()
    fw.advance_to(t_ms)            # run the period updates and the failsafe check
    reply = fw.receive(wire_bytes) # process host bytes at the current time
    fw.pulses_ticks, fw.pulses_us, fw.enabled, fw.failsafe, fw.counters

Timing, as the C firmware (held to it in simavr by tests/test_firmware.py): servo periods
start at 0, P, 2P, ... ms (``period_ms``, 20 by default, SET_FRAME_PERIOD 3..20); the pulse
of the period that starts at S is computed at S - 1 ms (:data:`LEAD_MS`), so bytes received
from S - 1 on miss it. ``pulses_ticks`` is the last pulse computed; it is on the pins from
``last_period_start_ms`` (when that is in the past) or from then on.

:mod:`gimbal_vbac.sim.target` serves it in real time on a pty, a socket or ``sim://``.
"""


from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Optional

from ..link import protocol as P
from ..link.protocol import NakCode, ResetCause, ServoCalibration

__all__ = ["SimulatedFirmware", "FirmwareCounters", "EEPROM_SIZE", "FW_VERSION", "PERIOD_MS",
           "LEAD_MS", "EEPROM_SLOTS", "EEPROM_BOOT_ADDR", "encode_eeprom_record"]

FW_VERSION = (0, 4, 0)          # firmware version the shared vectors pin (PROTOCOL.md §8)
PERIOD_MS = 20                  # default servo frame period: 50 Hz (PROTOCOL.md §5)
LEAD_MS = 1                     # a period's pulse is computed 1 ms before the period starts
RATE_CAP_MS = 60                # setpoint extrapolation stops 60 ms after it arrived (§4)
EEPROM_SIZE = 1024              # ATmega32U4 EEPROM
EEPROM_MAGIC = 0x4756           # 'GV' as u16, little-endian on the wire/in EEPROM: 56 47
EEPROM_RECORD_VERSION = 3      # v3: seq, period_ms; two slots (v2: hold_ms, release_ms, action)
EEPROM_SLOTS = (0, 64)          # record slots A and B (PROTOCOL.md §4 SAVE_CALIBRATION)
EEPROM_BOOT_ADDR = 128          # cold-boot counter: the high byte of boot_id
# magic u16, version u8, seq u16, 3 x 9 calibration, hold u16 release u16 action u8, period u8
EEPROM_RECORD_LEN = 5 + 3 * 9 + 6 + 2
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
                         release_ms: int, action: int, period_ms: int = PERIOD_MS,
                         seq: int = 1) -> bytes:
    """One SAVE_CALIBRATION record (40 bytes, for slot A or B): magic, version, seq,
    calibrations, failsafe settings, frame period, CRC (PROTOCOL.md §4)."""
    body = struct.pack("<HBH", EEPROM_MAGIC, EEPROM_RECORD_VERSION, seq & 0xFFFF) + \
        b"".join(c.pack() for c in calibrations) + \
        struct.pack("<HHBB", hold_ms, release_ms, action, period_ms)
    return body + struct.pack("<H", P.crc16_ccitt_false(body))


@dataclass(frozen=True)
class _Record:
    seq: int
    calibrations: tuple[ServoCalibration, ...]
    hold_ms: int
    release_ms: int
    action: int
    period_ms: int


def _decode_eeprom_record(rec: bytes, caps: P.Caps) -> Optional[_Record]:
    """The record at one slot, or None when it is invalid (magic, version, CRC, or a value
    SET_CALIBRATION -- caps included --, SET_FAILSAFE or SET_FRAME_PERIOD would refuse)."""
    rec = bytes(rec[:EEPROM_RECORD_LEN])
    if len(rec) < EEPROM_RECORD_LEN:
        return None
    magic, version, seq = struct.unpack_from("<HBH", rec)
    if magic != EEPROM_MAGIC or version != EEPROM_RECORD_VERSION:
        return None
    crc = struct.unpack_from("<H", rec, EEPROM_RECORD_LEN - 2)[0]
    if crc != P.crc16_ccitt_false(rec[:-2]):
        return None
    cals = tuple(ServoCalibration.unpack_from(rec, 5 + 9 * i) for i in range(3))
    hold_ms, release_ms, action, period_ms = struct.unpack_from("<HHBB", rec, 5 + 27)
    if any(c.problems() or caps.problems(c) for c in cals) or \
            not _valid_failsafe(hold_ms, release_ms, action) or not _valid_period(period_ms):
        return None
    return _Record(seq, cals, hold_ms, release_ms, action, period_ms)


def _valid_failsafe(hold_ms: int, release_ms: int, action: int) -> bool:
    return TIMEOUT_MS_RANGE[0] <= hold_ms <= release_ms <= TIMEOUT_MS_RANGE[1] and \
        action in (0, 1, 2)


def _valid_period(period_ms: int) -> bool:
    return P.FRAME_PERIOD_MS_RANGE[0] <= period_ms <= P.FRAME_PERIOD_MS_RANGE[1]


def _clamp(x: int, lo: int, hi: int) -> int:
    return lo if x < lo else hi if x > hi else x


class SimulatedFirmware:
    """The firmware's protocol and servo state machine, per PROTOCOL.md §8.

    ``eeprom``: initial EEPROM image (shorter images are padded with 0xFF, the erased value);
    None means erased. ``caps``: the firmware's mechanical caps (the C firmware's compile-time
    defaults unless given). The EEPROM survives :meth:`reset`; everything else does not. A new
    SimulatedFirmware has just been powered on.
    """

    protocol_version = P.PROTOCOL_VERSION
    fw_version = FW_VERSION

    def __init__(self, eeprom: bytes | None = None, caps: P.Caps = P.DEFAULT_CAPS):
        self.eeprom = bytearray(b"\xff" * EEPROM_SIZE)
        if eeprom is not None:
            if len(eeprom) > EEPROM_SIZE:
                raise ValueError(f"EEPROM image of {len(eeprom)} bytes, expected at most "
                                 f"{EEPROM_SIZE}")
            self.eeprom[:len(eeprom)] = eeprom
        self.caps = caps
        self.boot_id = 0
        self.reset(ResetCause.POWER_ON, warm=False)

    # ---- state ------------------------------------------------------------------------------

    def reset(self, cause: int = ResetCause.WATCHDOG, warm: bool = True) -> None:
        """A reset: clock 0, disabled, centre pulses, HELLO needed; the EEPROM is kept.
        ``warm``: RAM survived (watchdog, reset pin): the boot id counts on in its low byte;
        otherwise a power cycle: the cold-boot counter in EEPROM counts (its high byte)."""
        if warm:
            self.boot_id = (self.boot_id & 0xFF00) | ((self.boot_id + 1) & 0xFF)
        else:
            cold = (self.eeprom[EEPROM_BOOT_ADDR] + 1) & 0xFF
            self.eeprom[EEPROM_BOOT_ADDR] = cold
            self.boot_id = cold << 8
        self.reset_cause = int(cause)
        self.now_ms = 0
        self._decoder = P.FrameDecoder()
        self._load_eeprom()
        self._last_start_ms = 0               # period 0 starts at reset (centre pulses)
        self._next_period_ms = self.period_ms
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
        self._version_ok = False              # SET_TARGETS, ENABLE, HOME need a HELLO first
        self._last_valid_ms = 0
        self._dropped = 0
        self._out_of_order = 0

    def _load_eeprom(self) -> None:
        """The newer valid record of slots A and B (seq compared mod 2^16), else defaults."""
        recs = [_decode_eeprom_record(self.eeprom[a:a + EEPROM_RECORD_LEN], self.caps)
                for a in EEPROM_SLOTS]
        a, b = recs
        # (int16)(seq_b - seq_a) > 0: B is newer (sequence numbers wrap at 2^16)
        use_b = b is not None and (a is None or 0 < ((b.seq - a.seq) & 0xFFFF) < 0x8000)
        rec = b if use_b else a
        self._rec_slot: Optional[int] = None
        if rec is None:
            self.calibrations = [P.DEFAULT_CALIBRATION] * 3
            self.hold_ms, self.release_ms = DEFAULT_HOLD_MS, DEFAULT_RELEASE_MS
            self.failsafe_action = P.FailsafeAction.HOLD
            self.period_ms = PERIOD_MS
            self.calibration_from_eeprom = False
            return
        self.calibrations = list(rec.calibrations)
        self.hold_ms, self.release_ms, self.failsafe_action = rec.hold_ms, rec.release_ms, rec.action
        self.period_ms = rec.period_ms
        self.calibration_from_eeprom = True
        self._rec_slot, self._rec_seq = (1 if use_b else 0), rec.seq

    def place_servos(self, pulses_ticks) -> None:
        """Put the servos at these pulse widths (ticks) as if they had been there since the
        reset: pulses and targets (the simulator's start at a pose other than the centres)."""
        ticks = [int(t) for t in pulses_ticks]
        if len(ticks) != P.SERVO_COUNT:
            raise ValueError(f"expected {P.SERVO_COUNT} pulse widths, got {len(ticks)}")
        self._pulses = list(ticks)
        self._targets = list(ticks)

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

    @property
    def last_period_start_ms(self) -> int:
        """Start (ms) of the period whose pulse :attr:`pulses_ticks` is: its rising edge."""
        return self._last_start_ms

    @property
    def next_period_start_ms(self) -> int:
        """Start (ms) of the period after that one (its pulse is computed LEAD_MS before)."""
        return self._next_period_ms

    def status(self, stamp: int = 0) -> P.Status:
        """The STATUS message the firmware would send now (``stamp``: GET_STATUS's)."""
        flags = (P.STATUS_ENABLED if self.enabled else 0) | \
            (P.STATUS_FAILSAFE if self.failsafe else 0) | \
            (P.STATUS_CAL_EEPROM if self.calibration_from_eeprom else 0) | \
            (P.STATUS_FAILSAFE_ACTION if self._active_action is not None else 0)
        for i, lim in enumerate(self._at_limit):
            if lim:
                flags |= 1 << (P.STATUS_AT_LIMIT_SHIFT + i)
        c = self.counters
        nxt = self._last_start_ms if self.now_ms < self._last_start_ms else self._next_period_ms
        return P.Status(self.pulses_ticks, flags, c.crc_errors, c.framing_errors, c.dropped,
                        c.out_of_order, self.now_ms & 0xFFFFFFFF, 0, nxt - self.now_ms,
                        self.period_ms, self.boot_id, self.reset_cause, 0, stamp)

    def hello_reply(self) -> P.HelloReply:
        flags = (P.HELLO_ENABLED if self.enabled else 0) | \
            (P.HELLO_FAILSAFE if self.failsafe else 0) | \
            (P.HELLO_CAL_EEPROM if self.calibration_from_eeprom else 0)
        return P.HelloReply(self.protocol_version, self.fw_version, P.SERVO_COUNT, flags,
                            self.hold_ms, self.release_ms, self.failsafe_action,
                            tuple(self.calibrations), self.period_ms, self.boot_id,
                            self.reset_cause, self.caps)

    # ---- time -------------------------------------------------------------------------------

    def advance_to(self, t_ms: int) -> None:
        """Advance the clock to ``t_ms``: each period update due by then runs (at S - 1 for the
        period starting at S: failsafe check, pulse update), then the failsafe check at
        ``t_ms``. The clock never goes back."""
        if t_ms < self.now_ms:
            raise ValueError(f"clock cannot go back: now {self.now_ms} ms, asked {t_ms} ms")
        while self._next_period_ms - LEAD_MS <= t_ms:
            start = self._next_period_ms
            self.now_ms = start - LEAD_MS
            self._failsafe_check()
            self._period_update(start)
            self._last_start_ms = start
            self._next_period_ms = start + self.period_ms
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

    def _period_update(self, start_ms: int) -> None:
        """The pulse of the period starting at ``start_ms``: target extrapolated to then, one
        slew step of max_speed * period_ms / 1000 ticks."""
        if not self.enabled:
            return
        if self._setpoint is not None:
            offsets, rates, t_rx = self._setpoint
            self._apply_setpoint(offsets, rates, min(start_ms - t_rx, RATE_CAP_MS))
        for i, cal in enumerate(self.calibrations):
            step = max(1, cal.max_speed_ticks_s * self.period_ms // 1000)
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
            if isinstance(item, P.WireFrame):
                out += self._handle(item)
        return bytes(out)

    def _track_seq(self, frame: P.WireFrame) -> bool:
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

    # Frame types whose handler moves the servos: refused until a HELLO with our protocol
    # version (NAK VERSION, PROTOCOL.md §4).
    _MOTION_TYPES = (P.SetTargets.TYPE, P.Enable.TYPE, P.Home.TYPE, P.PresetPulses.TYPE)

    def _handle(self, frame: P.WireFrame) -> bytes:
        """One valid frame: sequence tracking and the checks every type shares, then the
        handler of its type from :attr:`_HANDLERS` (one method per type, as the C core's
        switch). A handler returns the reply message, or None for no reply."""
        self._last_valid_ms = self.now_ms
        self._frame_in_order = self._track_seq(frame)
        t = frame.type
        cls = P.message_class(t)
        handler = self._HANDLERS.get(cls)
        if handler is None or t >= 0x80:
            reply: Optional[P.Message] = P.Nak(t, NakCode.UNKNOWN_TYPE)
        elif t in self._MOTION_TYPES and not self._version_ok:
            reply = P.Nak(t, NakCode.VERSION)
        else:
            try:
                msg = cls.from_payload(frame.payload)
            except P.WireError:
                reply = P.Nak(t, NakCode.LENGTH)
            else:
                reply = handler(self, msg)
        return b"" if reply is None else P.encode_frame(reply, frame.seq)

    def _hello_received(self, msg: P.Hello) -> P.Message:
        self._version_ok = msg.protocol_version == self.protocol_version
        return self.hello_reply()

    def _set_targets_received(self, msg: P.SetTargets) -> Optional[P.Message]:
        if not self.enabled or self.failsafe:
            return P.Nak(msg.TYPE, NakCode.STATE)
        if not self._frame_in_order:
            return None         # stale setpoint: ignored (counted as out of order)
        rates = msg.rates_ticks_s or (0, 0, 0)
        self._setpoint = (msg.offsets_ticks, rates, self.now_ms)
        self._apply_setpoint(msg.offsets_ticks, rates, 0)
        self._max_step = msg.max_step_ticks or 0
        return None

    def _enable_received(self, msg: P.Enable) -> P.Message:
        if self.failsafe:
            return P.Nak(msg.TYPE, NakCode.STATE)
        self.enabled = True
        self._set_targets(self._held_targets())
        return P.Ack(msg.TYPE)

    def _disable_received(self, msg: P.Disable) -> P.Message:
        self.enabled = False
        return P.Ack(msg.TYPE)

    def _home_received(self, msg: P.Home) -> P.Message:
        if not self.enabled or self.failsafe:
            return P.Nak(msg.TYPE, NakCode.STATE)
        self._set_targets([c.centre_ticks for c in self.calibrations])
        return P.Ack(msg.TYPE)

    def _set_calibration_received(self, msg: P.SetCalibration) -> P.Message:
        if msg.servo >= P.SERVO_COUNT or msg.calibration.problems():
            return P.Nak(msg.TYPE, NakCode.VALUE)
        if self.caps.problems(msg.calibration):
            return P.Nak(msg.TYPE, NakCode.CAP)
        i, cal = msg.servo, msg.calibration
        self.calibrations[i] = cal
        # Only the target is clamped: the commanded pulse moves into the new range
        # through the slew limiter (never a jump, PROTOCOL.md §4).
        clamped = _clamp(self._targets[i], cal.min_ticks, cal.max_ticks)
        if clamped != self._targets[i]:
            self._targets[i] = clamped
            self._at_limit[i] = True
        return P.Ack(msg.TYPE)

    def _save_calibration_received(self, msg: P.SaveCalibration) -> P.Message:
        """Into the slot that does not hold the newest valid record, seq one more than it
        (1 without one); written at once here (the AVR writes it in the background)."""
        slot = 0 if self._rec_slot is None else 1 - self._rec_slot
        seq = 1 if self._rec_slot is None else (self._rec_seq + 1) & 0xFFFF
        rec = encode_eeprom_record(tuple(self.calibrations), self.hold_ms, self.release_ms,
                                   self.failsafe_action, self.period_ms, seq)
        addr = EEPROM_SLOTS[slot]
        self.eeprom[addr:addr + len(rec)] = rec
        if bytes(self.eeprom[addr:addr + len(rec)]) != rec:   # read-back, as the firmware
            return P.Nak(msg.TYPE, NakCode.EEPROM)
        self._rec_slot, self._rec_seq = slot, seq
        self.calibration_from_eeprom = True
        return P.Ack(msg.TYPE)

    def _get_status_received(self, msg: P.GetStatus) -> P.Message:
        return self.status(msg.stamp or 0)

    def _ping_received(self, msg: P.Ping) -> P.Message:
        return P.Pong(msg.data)

    def _clear_failsafe_received(self, msg: P.ClearFailsafe) -> P.Message:
        self.failsafe = False
        self._active_action = None
        self._set_targets(self._held_targets())
        return P.Ack(msg.TYPE)

    def _set_failsafe_received(self, msg: P.SetFailsafe) -> P.Message:
        if not _valid_failsafe(msg.hold_ms, msg.release_ms, msg.action):
            return P.Nak(msg.TYPE, NakCode.VALUE)
        self.hold_ms, self.release_ms = msg.hold_ms, msg.release_ms
        self.failsafe_action = msg.action
        return P.Ack(msg.TYPE)

    def _set_frame_period_received(self, msg: P.SetFramePeriod) -> P.Message:
        """From the next pulse computed on; the period already computed keeps its length."""
        if not _valid_period(msg.period_ms):
            return P.Nak(msg.TYPE, NakCode.VALUE)
        self.period_ms = msg.period_ms
        return P.Ack(msg.TYPE)

    def _preset_pulses_received(self, msg: P.PresetPulses) -> P.Message:
        """While disabled and not latched: pulses and targets := the offsets, clamped into the
        calibration range (at-limit as SET_TARGETS; no setpoint, max_step or rate left), so
        that the next ENABLE starts there. Enabled: NAK 4 (SET_TARGETS is the way); latched:
        NAK 4 (the firmware's own pulses are where it left the servos; CLEAR_FAILSAFE first).
        Nothing is output while disabled (the C core also loads the pulse registers at once:
        an ENABLE before the next period update must not output the old widths)."""
        if self.enabled or self.failsafe:
            return P.Nak(msg.TYPE, NakCode.STATE)
        raw = [c.centre_ticks + c.direction * o for c, o in zip(self.calibrations, msg.offsets_ticks)]
        pulses = [_clamp(r, c.min_ticks, c.max_ticks) for r, c in zip(raw, self.calibrations)]
        self._pulses = list(pulses)
        self._set_targets(pulses)
        self._at_limit = [p != r for p, r in zip(pulses, raw)]
        return P.Ack(msg.TYPE)

    # The host -> firmware frame types and their handlers (replies, 0x80 and up, are refused
    # as UNKNOWN_TYPE: the firmware never takes them from the host).
    _HANDLERS: dict = {
        P.Hello: _hello_received,
        P.SetTargets: _set_targets_received,
        P.Enable: _enable_received,
        P.Disable: _disable_received,
        P.Home: _home_received,
        P.SetCalibration: _set_calibration_received,
        P.SaveCalibration: _save_calibration_received,
        P.GetStatus: _get_status_received,
        P.Ping: _ping_received,
        P.ClearFailsafe: _clear_failsafe_received,
        P.SetFailsafe: _set_failsafe_received,
        P.SetFramePeriod: _set_frame_period_received,
        P.PresetPulses: _preset_pulses_received,
    }
