"""Serial protocol v3 between host and gimbal firmware (pure: no I/O, no clocks, no globals).

Normative spec: firmware/arduino/PROTOCOL.md. Three layers, as in bellows/zigpy:

- bytes: :func:`crc16_ccitt_false`, :func:`cobs_encode`, :func:`cobs_decode`;
- frames: :class:`WireFrame` (type, seq, payload), :func:`encode_frame` (message + seq -> wire bytes
  including the 0x00 delimiter) and the streaming :class:`FrameDecoder` (bytes in, frames and
  errors out, resynchronising on the delimiter, with a buffer cap and error counters);
- messages: one frozen dataclass per message type with ``to_payload()`` and
  ``from_payload()``; :func:`decode_message` turns a :class:`WireFrame` into one.

Every parse failure raises :class:`WireError` (a ValueError) with a one-line message that
names what was expected and what arrived, e.g. ``bad CRC: expected 0x1234, got 0xabcd`` or
``HELLO_REPLY: payload length 12, expected 38``.

Units follow the spec: pulses and offsets in ticks of 0.5 us, speeds in ticks/s, times in ms.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass, field
from typing import ClassVar, Iterable, Union

__all__ = [
    "PROTOCOL_VERSION", "TICKS_PER_US", "SERVO_COUNT", "MIN_BODY", "MAX_BODY", "MAX_PAYLOAD",
    "MAX_ENCODED", "MAX_PING_DATA", "NakCode", "FailsafeAction", "WireError",
    "crc16_ccitt_false", "cobs_encode", "cobs_decode", "WireFrame", "WireFrameError", "FrameDecoder",
    "encode_body", "encode_frame", "encode_raw_frame", "decode_body", "decode_message",
    "message_class", "type_name", "DEFAULT_CALIBRATION",
    "Message", "Hello", "SetTargets", "Enable", "Disable", "Home", "SetCalibration",
    "SaveCalibration", "GetStatus", "Ping", "ClearFailsafe", "SetFailsafe", "Ack", "HelloReply",
    "Status", "Pong", "Nak", "ServoCalibration", "SetFramePeriod", "PresetPulses", "Caps",
    "DEFAULT_CAPS",
    "ResetCause",
    "STATUS_SAVING", "STATUS_ENABLED", "STATUS_FAILSAFE", "FRAME_PERIOD_MS_RANGE",
    "STATUS_AT_LIMIT_SHIFT", "STATUS_CAL_EEPROM", "STATUS_FAILSAFE_ACTION", "HELLO_ENABLED", "HELLO_FAILSAFE",
    "HELLO_CAL_EEPROM",
]

PROTOCOL_VERSION = 3               # v3: caps, boot identity, frame period, clock echo (v2: failsafe)
TICKS_PER_US = 2                  # Timer1 at 16 MHz / 8: one tick is 0.5 us (PROTOCOL.md §3)
SERVO_COUNT = 3
MIN_BODY = 4                      # type + seq + crc16 (PROTOCOL.md §1)
MAX_BODY = 52                     # small frames: encoded + delimiter (54) + 1 fit one 64-byte
MAX_PAYLOAD = MAX_BODY - MIN_BODY # bank of the 32U4's USB endpoint (a full one blocks USB_Send)
MAX_ENCODED = MAX_BODY + 1        # COBS adds one code byte per 254 bytes; bodies are <= 52
MAX_PING_DATA = 8

# STATUS flags (PROTOCOL.md §4)
STATUS_ENABLED = 0x01
STATUS_FAILSAFE = 0x02
STATUS_AT_LIMIT_SHIFT = 2         # bits 2..4: servo 0..2 at limit
STATUS_CAL_EEPROM = 0x20
STATUS_FAILSAFE_ACTION = 0x40     # release_ms of silence passed: the failsafe action applied
STATUS_SAVING = 0x80              # an EEPROM save is being written (the ACK comes when done)
FRAME_PERIOD_MS_RANGE = (3, 20)   # SET_FRAME_PERIOD: 333..50 Hz (PROTOCOL.md §4)
# HELLO_REPLY flags
HELLO_ENABLED = 0x01
HELLO_FAILSAFE = 0x02
HELLO_CAL_EEPROM = 0x04


class NakCode:
    """NAK error codes (PROTOCOL.md §4)."""

    UNKNOWN_TYPE = 1
    LENGTH = 2
    VALUE = 3
    STATE = 4
    VERSION = 5
    EEPROM = 6
    CAP = 7

    NAMES: ClassVar[dict[int, str]] = {1: "unknown type", 2: "bad length", 3: "value out of range",
                                       4: "wrong state", 5: "protocol version mismatch",
                                       6: "EEPROM write failed",
                                       7: "outside the firmware's mechanical caps"}

    @classmethod
    def name(cls, code: int) -> str:
        return cls.NAMES.get(code, f"code {code}")


class ResetCause:
    """HELLO_REPLY / STATUS reset_cause codes (PROTOCOL.md §4, boot identity)."""

    UNKNOWN = 0
    POWER_ON = 1
    EXTERNAL = 2
    BROWN_OUT = 3
    WATCHDOG = 4
    BOOTLOADER = 5
    UPLOAD = 6

    NAMES: ClassVar[dict[int, str]] = {
        0: "unknown", 1: "power-on", 2: "reset pin", 3: "brown-out",
        4: "watchdog (the firmware's main loop hung)",
        5: "bootloader (reset button or brown-out; the servos were limp for ~8 s)",
        6: "upload request (1200-baud touch)"}

    @classmethod
    def name(cls, code: int) -> str:
        return cls.NAMES.get(code, f"code {code}")


class FailsafeAction:
    """SET_FAILSAFE actions (PROTOCOL.md §4)."""

    HOLD = 0
    HOME = 1
    RELEASE = 2

    BY_NAME: ClassVar[dict[str, int]] = {"hold": 0, "home": 1, "release": 2}
    NAMES: ClassVar[dict[int, str]] = {0: "hold", 1: "home", 2: "release"}


class WireError(ValueError):
    """A frame or payload that does not follow the protocol; the message is one line."""


# --------------------------------------------------------------------------------------------
# Bytes: CRC and COBS
# --------------------------------------------------------------------------------------------

def crc16_ccitt_false(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final XOR.

    Check value: ``crc16_ccitt_false(b"123456789") == 0x29B1``. The standard library's
    ``binascii.crc_hqx`` is this CRC with a caller-given init (C, ~20x a Python table loop).
    """
    return binascii.crc_hqx(data, crc)


def cobs_encode(data: bytes | bytearray) -> bytes:
    """COBS-encode ``data`` (output contains no 0x00; the caller appends the delimiter).

    Each run between zeros becomes (length + 1, run), runs of 254 non-zero bytes are split
    off as (0xFF, 254 bytes). A final full block needs no trailing code byte (the form of
    Cheshire & Baker and of Wikipedia's examples); decoders accept both.
    """
    runs = bytes(data).split(b"\x00")
    last = len(runs) - 1
    out = bytearray()
    for k, run in enumerate(runs):
        while len(run) >= 254:
            out.append(255)
            out += run[:254]
            run = run[254:]
            if not run and k == last:
                return bytes(out)
        out.append(len(run) + 1)
        out += run
    return bytes(out)


def cobs_decode(data: bytes | bytearray) -> bytes:
    """Decode one COBS block (without its delimiter); WireError when it is malformed."""
    data = bytes(data)
    if not data:
        raise WireError("COBS: empty block")
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise WireError(f"COBS: zero byte at offset {i}")
        end = i + code
        if end > n:
            raise WireError(f"COBS: code 0x{code:02x} at offset {i} runs past the end "
                                f"of the {n}-byte block")
        chunk = data[i + 1:end]
        if 0 in chunk:
            raise WireError(f"COBS: zero byte at offset {i + 1 + chunk.index(0)}")
        out += chunk
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class WireFrame:
    """A CRC-checked frame body: message type, sequence number and raw payload."""

    type: int
    seq: int
    payload: bytes


@dataclass(frozen=True)
class WireFrameError:
    """A frame the decoder discarded; ``kind`` is 'framing' or 'crc'; ``reason`` one line."""

    kind: str
    reason: str


def encode_body(msg_type: int, seq: int, payload: bytes) -> bytes:
    """type, seq, payload, CRC-16 (little-endian) -- the un-stuffed frame body."""
    if not 0 <= msg_type <= 0xFF:
        raise ValueError(f"message type {msg_type} out of range 0..255")
    if not 0 <= seq <= 0xFF:
        raise ValueError(f"sequence number {seq} out of range 0..255")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    head = bytes((msg_type, seq)) + bytes(payload)
    return head + struct.pack("<H", crc16_ccitt_false(head))


def encode_frame(msg: "Message", seq: int) -> bytes:
    """Wire bytes of ``msg`` with sequence number ``seq``: COBS(body) followed by 0x00."""
    return cobs_encode(encode_body(msg.TYPE, seq, msg.to_payload())) + b"\x00"


def encode_raw_frame(msg_type: int, seq: int, payload: bytes) -> bytes:
    """Wire bytes of an arbitrary (possibly invalid) type/payload, for tests and vectors."""
    return cobs_encode(encode_body(msg_type, seq, payload)) + b"\x00"


def decode_body(body: bytes) -> WireFrame:
    """Check length and CRC of an un-stuffed body and split it; WireError otherwise."""
    if len(body) < MIN_BODY:
        raise WireError(f"frame body of {len(body)} bytes, expected at least {MIN_BODY}")
    if len(body) > MAX_BODY:
        raise WireError(f"frame body of {len(body)} bytes, expected at most {MAX_BODY}")
    expected = crc16_ccitt_false(body[:-2])
    got = body[-2] | (body[-1] << 8)
    if expected != got:
        raise WireError(f"bad CRC: expected 0x{expected:04x}, got 0x{got:04x}")
    return WireFrame(body[0], body[1], bytes(body[2:-2]))


class FrameDecoder:
    """Streaming decoder: ``feed(bytes)`` returns the frames and errors completed by them.

    Bytes accumulate up to a 0x00 delimiter. A lone delimiter (empty frame) is ignored. More
    than ``max_encoded`` bytes before a delimiter is an overflow: one framing error, and the
    bytes up to and including the next 0x00 are discarded. Counters: ``frames``,
    ``framing_errors``, ``crc_errors``, ``bytes_in``. Never raises on input.
    """

    def __init__(self, max_encoded: int = MAX_ENCODED):
        self.max_encoded = max_encoded
        self._buf = bytearray()
        self._discarding = False
        self.frames = 0
        self.framing_errors = 0
        self.crc_errors = 0
        self.bytes_in = 0

    def reset(self) -> None:
        """Drop a partial frame (e.g. after reopening the port); counters are kept."""
        self._buf.clear()
        self._discarding = False

    @property
    def pending(self) -> int:
        """Bytes of an unfinished frame held in the buffer."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Union[WireFrame, WireFrameError]]:
        out: list[Union[WireFrame, WireFrameError]] = []
        data = bytes(data)
        self.bytes_in += len(data)
        start = 0
        while start < len(data):
            end = data.find(0, start)
            chunk = data[start:] if end < 0 else data[start:end]
            if self._discarding:
                if end >= 0:
                    self._discarding = False
            else:
                room = self.max_encoded - len(self._buf)
                if len(chunk) > room:
                    self._buf.clear()
                    self.framing_errors += 1
                    out.append(WireFrameError("framing", f"no delimiter within {self.max_encoded} "
                                                     f"bytes (frame too long)"))
                    self._discarding = end < 0
                else:
                    self._buf += chunk
                    if end >= 0:
                        if self._buf:
                            out.append(self._finish(bytes(self._buf)))
                        self._buf.clear()
            if end < 0:
                break
            start = end + 1
        return out

    def _finish(self, block: bytes) -> Union[WireFrame, WireFrameError]:
        try:
            body = cobs_decode(block)
        except WireError as exc:
            self.framing_errors += 1
            return WireFrameError("framing", str(exc))
        if not MIN_BODY <= len(body) <= MAX_BODY:
            self.framing_errors += 1
            return WireFrameError("framing", f"frame body of {len(body)} bytes, expected "
                                         f"{MIN_BODY}..{MAX_BODY}")
        try:
            frame = decode_body(body)
        except WireError as exc:
            self.crc_errors += 1
            return WireFrameError("crc", str(exc))
        self.frames += 1
        return frame


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------

def _check_int(name: str, value: int, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{name}: expected an integer in [{lo}, {hi}], got {value!r}")


_U8, _U16, _I16, _I8, _U32 = (0, 0xFF), (0, 0xFFFF), (-0x8000, 0x7FFF), (-0x80, 0x7F), (0, 0xFFFFFFFF)


class Message:
    """Base of all messages: ``TYPE`` and ``NAME`` class attributes, payload codec."""

    TYPE: ClassVar[int]
    NAME: ClassVar[str]
    LENGTH: ClassVar[int | None] = 0   # fixed payload length, None when variable

    def to_payload(self) -> bytes:
        return b""

    @classmethod
    def _check_length(cls, payload: bytes, allowed: Iterable[int] | None = None) -> None:
        allowed = tuple(allowed) if allowed is not None else (cls.LENGTH,)
        if len(payload) not in allowed:
            if len(allowed) > 3:
                exp = f"{min(allowed)}..{max(allowed)}"
            else:
                exp = " or ".join([", ".join(str(a) for a in allowed[:-1]), str(allowed[-1])]
                                  if len(allowed) > 1 else [str(allowed[0])])
            raise WireError(f"{cls.NAME}: payload length {len(payload)}, expected {exp}")

    @classmethod
    def from_payload(cls, payload: bytes) -> "Message":
        cls._check_length(payload)
        return cls()


@dataclass(frozen=True)
class Hello(Message):
    TYPE: ClassVar[int] = 0x01
    NAME: ClassVar[str] = "HELLO"
    LENGTH: ClassVar[int | None] = 1
    protocol_version: int = PROTOCOL_VERSION

    def __post_init__(self):
        _check_int("HELLO.protocol_version", self.protocol_version, *_U8)

    def to_payload(self) -> bytes:
        return bytes((self.protocol_version,))

    @classmethod
    def from_payload(cls, payload: bytes) -> "Hello":
        # Longer payloads are accepted (extra bytes ignored) so that a newer host's HELLO still
        # gets a HELLO_REPLY that names both versions (PROTOCOL.md §4).
        if len(payload) < 1:
            raise WireError(f"HELLO: payload length {len(payload)}, expected at least 1")
        return cls(payload[0])


@dataclass(frozen=True)
class SetTargets(Message):
    """Setpoint offsets from the centre pulse (ticks, before direction), optional max_step
    (ticks per servo period, 0 = none) and optional extrapolation rates (ticks/s, before
    direction). Rates need the max_step field on the wire: given rates, max_step None is 0."""

    TYPE: ClassVar[int] = 0x02
    NAME: ClassVar[str] = "SET_TARGETS"
    LENGTH: ClassVar[int | None] = None
    offsets_ticks: tuple[int, int, int] = (0, 0, 0)
    max_step_ticks: int | None = None     # None: field not sent
    rates_ticks_s: tuple[int, int, int] | None = None   # None: field not sent (rate 0)

    def __post_init__(self):
        object.__setattr__(self, "offsets_ticks", tuple(self.offsets_ticks))
        if len(self.offsets_ticks) != SERVO_COUNT:
            raise ValueError(f"SET_TARGETS.offsets_ticks: expected {SERVO_COUNT} values, got "
                             f"{len(self.offsets_ticks)}")
        for i, v in enumerate(self.offsets_ticks):
            _check_int(f"SET_TARGETS.offsets_ticks[{i}]", v, *_I16)
        if self.rates_ticks_s is not None:
            object.__setattr__(self, "rates_ticks_s", tuple(self.rates_ticks_s))
            if len(self.rates_ticks_s) != SERVO_COUNT:
                raise ValueError(f"SET_TARGETS.rates_ticks_s: expected {SERVO_COUNT} values, "
                                 f"got {len(self.rates_ticks_s)}")
            for i, v in enumerate(self.rates_ticks_s):
                _check_int(f"SET_TARGETS.rates_ticks_s[{i}]", v, *_I16)
            if self.max_step_ticks is None:
                object.__setattr__(self, "max_step_ticks", 0)
        if self.max_step_ticks is not None:
            _check_int("SET_TARGETS.max_step_ticks", self.max_step_ticks, *_U16)

    def to_payload(self) -> bytes:
        p = struct.pack("<3h", *self.offsets_ticks)
        if self.max_step_ticks is not None:
            p += struct.pack("<H", self.max_step_ticks)
        if self.rates_ticks_s is not None:
            p += struct.pack("<3h", *self.rates_ticks_s)
        return p

    @classmethod
    def from_payload(cls, payload: bytes) -> "SetTargets":
        cls._check_length(payload, (6, 8, 14))
        offsets = struct.unpack_from("<3h", payload)
        step = struct.unpack_from("<H", payload, 6)[0] if len(payload) >= 8 else None
        rates = struct.unpack_from("<3h", payload, 8) if len(payload) == 14 else None
        return cls(offsets, step, rates)


@dataclass(frozen=True)
class Enable(Message):
    TYPE: ClassVar[int] = 0x03
    NAME: ClassVar[str] = "ENABLE"


@dataclass(frozen=True)
class Disable(Message):
    TYPE: ClassVar[int] = 0x04
    NAME: ClassVar[str] = "DISABLE"


@dataclass(frozen=True)
class Home(Message):
    TYPE: ClassVar[int] = 0x05
    NAME: ClassVar[str] = "HOME"


@dataclass(frozen=True)
class ServoCalibration:
    """One servo's calibration as the firmware holds it (ticks, ticks/s)."""

    min_ticks: int = 1200
    max_ticks: int = 4800
    centre_ticks: int = 3000
    direction: int = 1
    max_speed_ticks_s: int = 12000

    STRUCT: ClassVar[struct.Struct] = struct.Struct("<HHHbH")

    def __post_init__(self):
        for name, rng in (("min_ticks", _U16), ("max_ticks", _U16), ("centre_ticks", _U16),
                          ("direction", _I8), ("max_speed_ticks_s", _U16)):
            _check_int(f"calibration.{name}", getattr(self, name), *rng)

    def pack(self) -> bytes:
        return self.STRUCT.pack(self.min_ticks, self.max_ticks, self.centre_ticks,
                                self.direction, self.max_speed_ticks_s)

    @classmethod
    def unpack_from(cls, data: bytes, offset: int = 0) -> "ServoCalibration":
        return cls(*cls.STRUCT.unpack_from(data, offset))

    def problems(self) -> list[str]:
        """Why the firmware would reject this calibration with NAK 3 (the mechanical caps,
        NAK 7, are :meth:`Caps.problems`); empty when valid."""
        out = []
        if not self.min_ticks < self.centre_ticks < self.max_ticks:
            out.append(f"expected min < centre < max, got {self.min_ticks} / "
                       f"{self.centre_ticks} / {self.max_ticks} ticks")
        if self.direction not in (1, -1):
            out.append(f"direction {self.direction}, expected +1 or -1")
        if self.max_speed_ticks_s < 1:
            out.append("max_speed 0 ticks/s, expected >= 1")
        return out


DEFAULT_CALIBRATION = ServoCalibration()


@dataclass(frozen=True)
class SetCalibration(Message):
    TYPE: ClassVar[int] = 0x06
    NAME: ClassVar[str] = "SET_CALIBRATION"
    LENGTH: ClassVar[int | None] = 10
    servo: int = 0
    calibration: ServoCalibration = field(default_factory=ServoCalibration)

    def __post_init__(self):
        _check_int("SET_CALIBRATION.servo", self.servo, *_U8)

    def to_payload(self) -> bytes:
        return bytes((self.servo,)) + self.calibration.pack()

    @classmethod
    def from_payload(cls, payload: bytes) -> "SetCalibration":
        cls._check_length(payload)
        return cls(payload[0], ServoCalibration.unpack_from(payload, 1))


@dataclass(frozen=True)
class SaveCalibration(Message):
    TYPE: ClassVar[int] = 0x07
    NAME: ClassVar[str] = "SAVE_CALIBRATION"


@dataclass(frozen=True)
class GetStatus(Message):
    """Request a STATUS; ``stamp`` (u32, optional) is echoed in it, so that the host can time
    the round trip of that very request (the clock sync's samples)."""

    TYPE: ClassVar[int] = 0x08
    NAME: ClassVar[str] = "GET_STATUS"
    LENGTH: ClassVar[int | None] = None
    stamp: int | None = None

    def __post_init__(self):
        if self.stamp is not None:
            _check_int("GET_STATUS.stamp", self.stamp, *_U32)

    def to_payload(self) -> bytes:
        return b"" if self.stamp is None else struct.pack("<I", self.stamp)

    @classmethod
    def from_payload(cls, payload: bytes) -> "GetStatus":
        cls._check_length(payload, (0, 4))
        return cls(struct.unpack("<I", payload)[0] if payload else None)


@dataclass(frozen=True)
class Ping(Message):
    TYPE: ClassVar[int] = 0x09
    NAME: ClassVar[str] = "PING"
    LENGTH: ClassVar[int | None] = None
    data: bytes = b""

    def __post_init__(self):
        object.__setattr__(self, "data", bytes(self.data))
        if len(self.data) > MAX_PING_DATA:
            raise ValueError(f"PING.data: expected at most {MAX_PING_DATA} bytes, got "
                             f"{len(self.data)}")

    def to_payload(self) -> bytes:
        return self.data

    @classmethod
    def from_payload(cls, payload: bytes) -> "Ping":
        cls._check_length(payload, range(MAX_PING_DATA + 1))
        return cls(bytes(payload))


@dataclass(frozen=True)
class ClearFailsafe(Message):
    TYPE: ClassVar[int] = 0x0A
    NAME: ClassVar[str] = "CLEAR_FAILSAFE"


@dataclass(frozen=True)
class SetFailsafe(Message):
    TYPE: ClassVar[int] = 0x0B
    NAME: ClassVar[str] = "SET_FAILSAFE"
    LENGTH: ClassVar[int | None] = 5
    hold_ms: int = 250          # silence before the failsafe latches and holds (stage 1)
    release_ms: int = 3000      # silence before `action` applies (stage 2), >= hold_ms
    action: int = FailsafeAction.HOLD

    def __post_init__(self):
        _check_int("SET_FAILSAFE.hold_ms", self.hold_ms, *_U16)
        _check_int("SET_FAILSAFE.release_ms", self.release_ms, *_U16)
        _check_int("SET_FAILSAFE.action", self.action, *_U8)

    def to_payload(self) -> bytes:
        return struct.pack("<HHB", self.hold_ms, self.release_ms, self.action)

    @classmethod
    def from_payload(cls, payload: bytes) -> "SetFailsafe":
        cls._check_length(payload)
        return cls(*struct.unpack("<HHB", payload))


@dataclass(frozen=True)
class SetFramePeriod(Message):
    """Servo frame period in whole ms, 3..20 (333..50 Hz), PROTOCOL.md §4."""

    TYPE: ClassVar[int] = 0x0C
    NAME: ClassVar[str] = "SET_FRAME_PERIOD"
    LENGTH: ClassVar[int | None] = 1
    period_ms: int = 20

    def __post_init__(self):
        _check_int("SET_FRAME_PERIOD.period_ms", self.period_ms, *_U8)

    def to_payload(self) -> bytes:
        return bytes((self.period_ms,))

    @classmethod
    def from_payload(cls, payload: bytes) -> "SetFramePeriod":
        cls._check_length(payload)
        return cls(payload[0])


@dataclass(frozen=True)
class PresetPulses(Message):
    """While disabled: set the commanded pulses and the targets to these offsets (ticks from
    the centre pulse, before direction, as SET_TARGETS; the firmware clamps them into the
    calibration range), so that the next ENABLE starts from where the servos are instead of
    the centre pulses (PROTOCOL.md §4). ACK; NAK 4 while enabled or while the failsafe is
    latched. Firmware 0.4.0 and later (0.3.0 answers NAK 1, unknown type)."""

    TYPE: ClassVar[int] = 0x0D
    NAME: ClassVar[str] = "PRESET_PULSES"
    LENGTH: ClassVar[int | None] = 6
    offsets_ticks: tuple[int, int, int] = (0, 0, 0)

    def __post_init__(self):
        object.__setattr__(self, "offsets_ticks", tuple(self.offsets_ticks))
        if len(self.offsets_ticks) != SERVO_COUNT:
            raise ValueError(f"PRESET_PULSES.offsets_ticks: expected {SERVO_COUNT} values, got "
                             f"{len(self.offsets_ticks)}")
        for i, v in enumerate(self.offsets_ticks):
            _check_int(f"PRESET_PULSES.offsets_ticks[{i}]", v, *_I16)

    def to_payload(self) -> bytes:
        return struct.pack("<3h", *self.offsets_ticks)

    @classmethod
    def from_payload(cls, payload: bytes) -> "PresetPulses":
        cls._check_length(payload)
        return cls(struct.unpack("<3h", payload))


@dataclass(frozen=True)
class Caps:
    """The firmware's compile-time mechanical caps (HELLO_REPLY): pulse range in ticks and
    the fastest max_speed in ticks/s a calibration may ask for."""

    min_ticks: int = 1000
    max_ticks: int = 5000
    max_speed_ticks_s: int = 16000

    def problems(self, cal: "ServoCalibration") -> list[str]:
        """Why the firmware would NAK this calibration with code 7; empty when it fits."""
        out = []
        if cal.min_ticks < self.min_ticks:
            out.append(f"min {cal.min_ticks / TICKS_PER_US:g} us below the firmware's cap "
                       f"{self.min_ticks / TICKS_PER_US:g} us (GIMBAL_MIN_PULSE_US)")
        if cal.max_ticks > self.max_ticks:
            out.append(f"max {cal.max_ticks / TICKS_PER_US:g} us above the firmware's cap "
                       f"{self.max_ticks / TICKS_PER_US:g} us (GIMBAL_MAX_PULSE_US)")
        if cal.max_speed_ticks_s > self.max_speed_ticks_s:
            out.append(f"max_speed {cal.max_speed_ticks_s / TICKS_PER_US:g} us/s above the "
                       f"firmware's cap {self.max_speed_ticks_s / TICKS_PER_US:g} us/s "
                       f"(GIMBAL_MAX_SPEED_US_S)")
        return out


DEFAULT_CAPS = Caps()


@dataclass(frozen=True)
class Ack(Message):
    TYPE: ClassVar[int] = 0x80
    NAME: ClassVar[str] = "ACK"
    LENGTH: ClassVar[int | None] = 1
    acked_type: int = 0

    def __post_init__(self):
        _check_int("ACK.acked_type", self.acked_type, *_U8)

    def to_payload(self) -> bytes:
        return bytes((self.acked_type,))

    @classmethod
    def from_payload(cls, payload: bytes) -> "Ack":
        cls._check_length(payload)
        return cls(payload[0])


@dataclass(frozen=True)
class HelloReply(Message):
    """The handshake reply (PROTOCOL.md §4): versions, flags, failsafe settings, the frame
    period, the boot identity, the firmware's mechanical caps and the three calibrations."""

    TYPE: ClassVar[int] = 0x81
    NAME: ClassVar[str] = "HELLO_REPLY"
    LENGTH: ClassVar[int | None] = 48
    protocol_version: int = PROTOCOL_VERSION
    fw_version: tuple[int, int, int] = (0, 0, 0)
    servo_count: int = SERVO_COUNT
    flags: int = 0
    hold_ms: int = 250
    release_ms: int = 3000
    action: int = FailsafeAction.HOLD
    calibrations: tuple[ServoCalibration, ...] = (DEFAULT_CALIBRATION,) * 3
    period_ms: int = 20
    boot_id: int = 0
    reset_cause: int = ResetCause.POWER_ON
    caps: Caps = DEFAULT_CAPS

    # version(5) flags(1) hold release action(5) period(1) boot_id reset_cause(3) caps(6)
    _HEAD: ClassVar[struct.Struct] = struct.Struct("<BBBBBBHHBBHBHHH")
    _VERSION_HEAD: ClassVar[struct.Struct] = struct.Struct("<BBBBB")

    def __post_init__(self):
        object.__setattr__(self, "fw_version", tuple(self.fw_version))
        object.__setattr__(self, "calibrations", tuple(self.calibrations))
        if len(self.fw_version) != 3:
            raise ValueError(f"HELLO_REPLY.fw_version: expected 3 numbers, got {self.fw_version!r}")
        if len(self.calibrations) != SERVO_COUNT:
            raise ValueError(f"HELLO_REPLY.calibrations: expected {SERVO_COUNT}, got "
                             f"{len(self.calibrations)}")

    @property
    def enabled(self) -> bool:
        return bool(self.flags & HELLO_ENABLED)

    @property
    def failsafe(self) -> bool:
        return bool(self.flags & HELLO_FAILSAFE)

    @property
    def calibration_from_eeprom(self) -> bool:
        return bool(self.flags & HELLO_CAL_EEPROM)

    @property
    def fw_version_str(self) -> str:
        return ".".join(str(v) for v in self.fw_version)

    @property
    def reset_cause_name(self) -> str:
        return ResetCause.name(self.reset_cause)

    def to_payload(self) -> bytes:
        return self._HEAD.pack(self.protocol_version, *self.fw_version, self.servo_count,
                               self.flags, self.hold_ms, self.release_ms, self.action,
                               self.period_ms, self.boot_id, self.reset_cause,
                               self.caps.min_ticks, self.caps.max_ticks,
                               self.caps.max_speed_ticks_s) + \
            b"".join(c.pack() for c in self.calibrations)

    @classmethod
    def from_payload(cls, payload: bytes) -> "HelloReply":
        if len(payload) != cls.LENGTH and len(payload) >= cls._VERSION_HEAD.size and \
                payload[0] != PROTOCOL_VERSION:
            # Another protocol version may use another layout: its first five bytes
            # (version, firmware version, servo count) are fixed, so that the host can report
            # the mismatch instead of a length error (PROTOCOL.md §4 HELLO). The rest is
            # left at the defaults.
            pv, a, b, c, n = cls._VERSION_HEAD.unpack_from(payload)
            return cls(pv, (a, b, c), n)
        cls._check_length(payload)
        (pv, a, b, c, n, flags, hold, release, action, period, boot_id, cause, cap_min,
         cap_max, cap_speed) = cls._HEAD.unpack_from(payload)
        cals = tuple(ServoCalibration.unpack_from(payload, cls._HEAD.size + 9 * i)
                     for i in range(SERVO_COUNT))
        return cls(pv, (a, b, c), n, flags, hold, release, action, cals, period, boot_id, cause,
                   Caps(cap_min, cap_max, cap_speed))


@dataclass(frozen=True)
class Status(Message):
    """The firmware's state (PROTOCOL.md §4): pulses, flags, counters, its clock (ms and
    ticks of 0.5 us into the ms) and where the next servo period starts, the frame period,
    the boot identity, late period updates and the GET_STATUS stamp echoed."""

    TYPE: ClassVar[int] = 0x88
    NAME: ClassVar[str] = "STATUS"
    LENGTH: ClassVar[int | None] = 32
    pulses_ticks: tuple[int, int, int] = (3000, 3000, 3000)
    flags: int = 0
    crc_errors: int = 0
    framing_errors: int = 0
    dropped: int = 0
    out_of_order: int = 0
    uptime_ms: int = 0
    uptime_frac_ticks: int = 0    # 0..1999 ticks of 0.5 us after uptime_ms (0 in the simulator)
    next_period_ms: int = 20      # ms from uptime_ms to the next servo period start
    period_ms: int = 20
    boot_id: int = 0
    reset_cause: int = ResetCause.POWER_ON
    late_periods: int = 0
    stamp: int = 0                # GET_STATUS's stamp, echoed

    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<3HBHHHHIHBBHBHI")

    def __post_init__(self):
        object.__setattr__(self, "pulses_ticks", tuple(self.pulses_ticks))
        if len(self.pulses_ticks) != SERVO_COUNT:
            raise ValueError(f"STATUS.pulses_ticks: expected {SERVO_COUNT} values")

    @property
    def enabled(self) -> bool:
        return bool(self.flags & STATUS_ENABLED)

    @property
    def failsafe(self) -> bool:
        return bool(self.flags & STATUS_FAILSAFE)

    @property
    def at_limit(self) -> tuple[bool, bool, bool]:
        return tuple(bool(self.flags >> (STATUS_AT_LIMIT_SHIFT + i) & 1) for i in range(3))

    @property
    def calibration_from_eeprom(self) -> bool:
        return bool(self.flags & STATUS_CAL_EEPROM)

    @property
    def failsafe_action_applied(self) -> bool:
        """release_ms of silence passed: the failsafe action (home, release) is in force."""
        return bool(self.flags & STATUS_FAILSAFE_ACTION)

    @property
    def saving(self) -> bool:
        """An EEPROM save is being written."""
        return bool(self.flags & STATUS_SAVING)

    @property
    def uptime_s(self) -> float:
        """The firmware clock when the reply was built, s (to 0.5 us on the board)."""
        return self.uptime_ms / 1000.0 + self.uptime_frac_ticks / (1000.0 * 1000 * TICKS_PER_US)

    @property
    def next_period_start_ms(self) -> int:
        """Firmware time (ms) of the next servo period start (a rising edge of the pulses)."""
        return self.uptime_ms + self.next_period_ms

    @property
    def pulses_us(self) -> tuple[float, float, float]:
        return tuple(p / TICKS_PER_US for p in self.pulses_ticks)

    def to_payload(self) -> bytes:
        return self._STRUCT.pack(*self.pulses_ticks, self.flags, self.crc_errors,
                                 self.framing_errors, self.dropped, self.out_of_order,
                                 self.uptime_ms, self.uptime_frac_ticks, self.next_period_ms,
                                 self.period_ms, self.boot_id, self.reset_cause,
                                 self.late_periods, self.stamp)

    @classmethod
    def from_payload(cls, payload: bytes) -> "Status":
        cls._check_length(payload)
        v = cls._STRUCT.unpack(payload)
        return cls(v[0:3], *v[3:])


@dataclass(frozen=True)
class Pong(Message):
    TYPE: ClassVar[int] = 0x89
    NAME: ClassVar[str] = "PONG"
    LENGTH: ClassVar[int | None] = None
    data: bytes = b""

    def __post_init__(self):
        object.__setattr__(self, "data", bytes(self.data))
        if len(self.data) > MAX_PING_DATA:
            raise ValueError(f"PONG.data: expected at most {MAX_PING_DATA} bytes")

    def to_payload(self) -> bytes:
        return self.data

    @classmethod
    def from_payload(cls, payload: bytes) -> "Pong":
        cls._check_length(payload, range(MAX_PING_DATA + 1))
        return cls(bytes(payload))


@dataclass(frozen=True)
class Nak(Message):
    TYPE: ClassVar[int] = 0x8F
    NAME: ClassVar[str] = "NAK"
    LENGTH: ClassVar[int | None] = 2
    rejected_type: int = 0
    code: int = 0

    def __post_init__(self):
        _check_int("NAK.rejected_type", self.rejected_type, *_U8)
        _check_int("NAK.code", self.code, *_U8)

    @property
    def reason(self) -> str:
        return NakCode.name(self.code)

    def to_payload(self) -> bytes:
        return bytes((self.rejected_type, self.code))

    @classmethod
    def from_payload(cls, payload: bytes) -> "Nak":
        cls._check_length(payload)
        return cls(payload[0], payload[1])


_MESSAGES: dict[int, type[Message]] = {
    cls.TYPE: cls for cls in (Hello, SetTargets, Enable, Disable, Home, SetCalibration,
                              SaveCalibration, GetStatus, Ping, ClearFailsafe, SetFailsafe,
                              SetFramePeriod, PresetPulses, Ack, HelloReply, Status, Pong,
                              Nak)}


def message_class(msg_type: int) -> type[Message] | None:
    """The message class of a type byte, or None when the type is unknown."""
    return _MESSAGES.get(msg_type)


def type_name(msg_type: int) -> str:
    cls = _MESSAGES.get(msg_type)
    return cls.NAME if cls else f"type 0x{msg_type:02x}"


def decode_message(frame: WireFrame) -> Message:
    """Payload of a CRC-checked frame as its message; WireError on unknown type or length."""
    cls = _MESSAGES.get(frame.type)
    if cls is None:
        raise WireError(f"unknown message type 0x{frame.type:02x}")
    return cls.from_payload(frame.payload)
