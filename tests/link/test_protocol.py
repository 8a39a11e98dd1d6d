"""Pure protocol module: literal byte vectors, round trips, COBS edge cases, CRC, streaming
decoder under fragmentation/corruption (seeded, local RNGs), precise error messages."""

import json
import random
from pathlib import Path

import pytest
try:                                   # hypothesis is in the dev environment; CI needs it in
    from hypothesis import given, settings   # the [test] extras (see docs/link.md)
    from hypothesis import strategies as st
except ImportError:                    # pragma: no cover - the seeded fuzz loops below still run
    given = None

from gimbal_vbac.link import protocol as P
from gimbal_vbac.link.protocol import (WireFrame, FrameDecoder, WireFrameError, WireError, cobs_decode,
                                  cobs_encode, crc16_ccitt_false, decode_message, encode_frame)

VECTORS = json.loads((Path(__file__).resolve().parents[1] / "vectors" / "protocol_vectors.json").read_text())


def crc_bitwise(data: bytes) -> int:
    """Independent bit-by-bit CRC-16/CCITT-FALSE (the module uses a table)."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


# ---- CRC ------------------------------------------------------------------------------------

def test_crc_check_value():
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_ccitt_false(b"") == 0xFFFF


@pytest.mark.parametrize("case", VECTORS["crc"], ids=lambda c: c["data"][:16] or "empty")
def test_crc_vectors(case):
    data = bytes.fromhex(case["data"])
    assert crc16_ccitt_false(data) == int(case["crc"], 16) == crc_bitwise(data)


def test_crc_matches_bitwise_on_random_data():
    rng = random.Random(1234)
    for n in range(0, 64):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert crc16_ccitt_false(data) == crc_bitwise(data)


# ---- COBS -----------------------------------------------------------------------------------

# Wikipedia's COBS examples (the canonical form), delimiter left off.
COBS_LITERALS = [
    ("00", "0101"),
    ("0000", "010101"),
    ("00110000", "0102110101"),
    ("11220033", "0311220233"),
    ("11223344", "0511223344"),
    ("11000000", "0211010101"),
    ("", "01"),
]


@pytest.mark.parametrize("decoded,encoded", COBS_LITERALS)
def test_cobs_literals(decoded, encoded):
    assert cobs_encode(bytes.fromhex(decoded)).hex() == encoded
    assert cobs_decode(bytes.fromhex(encoded)).hex() == decoded


def test_cobs_254_and_255_byte_runs():
    run254 = bytes(range(1, 255))
    assert cobs_encode(run254) == b"\xff" + run254                 # no trailing code byte
    assert cobs_encode(b"\x00" + run254) == b"\x01\xff" + run254
    run255 = bytes(range(1, 256))
    assert cobs_encode(run255) == b"\xff" + run254 + b"\x02\xff"
    assert cobs_encode(bytes(range(2, 256)) + b"\x00") == b"\xff" + bytes(range(2, 256)) + b"\x01\x01"
    assert cobs_encode(bytes(range(3, 256)) + b"\x00\x01") == b"\xfe" + bytes(range(3, 256)) + b"\x02\x01"
    # The non-canonical form with a trailing 0x01 decodes to the same bytes.
    assert cobs_decode(b"\xff" + run254 + b"\x01") == run254
    for data in (run254, run255, b"\x00" + run254, run254 * 3, b"\x00" * 300):
        assert cobs_decode(cobs_encode(data)) == data
        assert 0 not in cobs_encode(data)


@pytest.mark.parametrize("case", VECTORS["cobs"], ids=lambda c: c["decoded"][:12] or "empty")
def test_cobs_vectors(case):
    decoded, encoded = bytes.fromhex(case["decoded"]), bytes.fromhex(case["encoded"])
    assert cobs_encode(decoded) == encoded
    assert cobs_decode(encoded) == decoded


def test_cobs_round_trip_random():
    rng = random.Random(99)
    for n in list(range(0, 300)) + [508, 509, 510, 600]:
        data = bytes(rng.choice((0, 0, rng.randrange(256))) for _ in range(n))
        enc = cobs_encode(data)
        assert 0 not in enc
        assert len(enc) <= n + 1 + n // 254
        assert cobs_decode(enc) == data


@pytest.mark.parametrize("block,msg", [
    (b"", "COBS: empty block"),
    (b"\x05\x11\x22", "COBS: code 0x05 at offset 0 runs past the end of the 3-byte block"),
    (b"\x03\x11\x00", "COBS: zero byte at offset 2"),
])
def test_cobs_decode_errors(block, msg):
    with pytest.raises(WireError) as exc:
        cobs_decode(block)
    assert str(exc.value) == msg


# ---- frames ---------------------------------------------------------------------------------

def test_hello_literal_bytes():
    # body 01 00 01 + CRC 0xeb8d little-endian; COBS: 02 01 | 04 01 8d eb; delimiter 00
    assert crc16_ccitt_false(b"\x01\x00\x01") == 0xEB8D
    assert encode_frame(P.Hello(1), 0).hex(" ") == "02 01 04 01 8d eb 00"


def test_set_targets_literal_bytes():
    msg = P.SetTargets((1000, -1000, 0))
    assert msg.to_payload().hex(" ") == "e8 03 18 fc 00 00"
    body = bytes((0x02, 0x01)) + msg.to_payload()
    crc = crc_bitwise(body)
    wire = cobs_encode(body + bytes((crc & 0xFF, crc >> 8))) + b"\x00"
    assert encode_frame(msg, 1) == wire
    assert P.SetTargets((1, 2, 3), 40).to_payload().hex(" ") == "01 00 02 00 03 00 28 00"
    with_rate = P.SetTargets((1, 2, 3), None, (-1, 256, 0))     # rates need the max_step field
    assert with_rate.max_step_ticks == 0
    assert with_rate.to_payload().hex(" ") == "01 00 02 00 03 00 00 00 ff ff 00 01 00 00"
    assert P.SetTargets.from_payload(with_rate.to_payload()) == with_rate


def test_preset_pulses_literal_bytes():
    # PROTOCOL.md §7: PRESET_PULSES (0x0D), seq 7, offsets +400, -300, 0 ticks: payload three
    # i16 little-endian; body 0d 07 90 01 d4 fe 00 00 + CRC; COBS blocks end at each zero
    msg = P.PresetPulses((400, -300, 0))
    assert msg.to_payload().hex(" ") == "90 01 d4 fe 00 00"
    assert crc_bitwise(bytes.fromhex("0d 07 90 01 d4 fe 00 00")) == 0x804A
    assert encode_frame(msg, 7).hex(" ") == "07 0d 07 90 01 d4 fe 01 03 4a 80 00"
    assert P.PresetPulses.from_payload(msg.to_payload()) == msg
    assert crc_bitwise(bytes.fromhex("80 07 0d")) == 0xBFFC          # its ACK
    assert encode_frame(P.Ack(0x0D), 7).hex(" ") == "06 80 07 0d fc bf 00"
    with pytest.raises(WireError, match="PRESET_PULSES: payload length 8, expected 6"):
        decode_message(WireFrame(0x0D, 0, b"\x00" * 8))
    with pytest.raises(ValueError, match=r"PRESET_PULSES.offsets_ticks\[2\]: expected an "
                                         r"integer in \[-32768, 32767\], got -32769"):
        P.PresetPulses((0, 0, -32769))
    with pytest.raises(ValueError, match="expected 3 values, got 4"):
        P.PresetPulses((0, 0, 0, 0))


def test_status_and_hello_reply_layout():
    # STATUS v3, 32 bytes (PROTOCOL.md §4): pulses, flags, 4 counters, uptime_ms, uptime_frac,
    # next_period_ms, period_ms, boot_id, reset_cause, late_periods, stamp
    st_ = P.Status((3240, 2760, 3100), 0x0D, 1, 2, 3, 4, 123456, 1999, 17, 3, 0x0102, 5, 7,
                   0xCAFEF00D)
    assert st_.to_payload().hex(" ") == ("a8 0c c8 0a 1c 0c 0d 01 00 02 00 03 00 04 00 "
                                         "40 e2 01 00 cf 07 11 03 02 01 05 07 00 0d f0 fe ca")
    assert st_.enabled and not st_.failsafe and st_.at_limit == (True, True, False)
    assert st_.pulses_us == (1620.0, 1380.0, 1550.0)
    assert st_.uptime_s == pytest.approx(123.456 + 1999 * 0.5e-6)
    assert st_.next_period_start_ms == 123473
    assert P.Status(flags=0x42).failsafe_action_applied and P.Status(flags=0x42).failsafe
    assert P.Status(flags=0x80).saving and not P.Status().saving
    assert P.Status.from_payload(st_.to_payload()) == st_
    # HELLO_REPLY v3, 48 bytes: versions, flags, failsafe, period, boot id, cause, caps, cals
    hr = P.HelloReply(3, (0, 3, 0), 3, 0x04, 250, 3000, 1, (P.ServoCalibration(),) * 3, 5,
                      0x0203, P.ResetCause.WATCHDOG, P.Caps(1000, 5000, 16000))
    pl = hr.to_payload()
    assert len(pl) == 48
    assert pl[:21].hex(" ") == ("03 00 03 00 03 04 fa 00 b8 0b 01 05 03 02 04 "
                                "e8 03 88 13 80 3e")
    assert pl[21:30].hex(" ") == "b0 04 c0 12 b8 0b 01 e0 2e"
    assert hr.calibration_from_eeprom and hr.fw_version_str == "0.3.0"
    assert hr.reset_cause_name.startswith("watchdog")
    assert P.HelloReply.from_payload(pl) == hr
    assert P.SetFailsafe(250, 3000, 2).to_payload().hex(" ") == "fa 00 b8 0b 02"
    assert P.SetFramePeriod(3).to_payload() == b"\x03"
    assert P.GetStatus(0x01020304).to_payload().hex(" ") == "04 03 02 01"
    assert P.GetStatus().to_payload() == b""
    with pytest.raises(WireError, match="GET_STATUS: payload length 2, expected 0 or 4"):
        P.GetStatus.from_payload(b"\x00\x00")


def test_caps_problems_name_the_compile_time_constant():
    caps = P.Caps(1000, 5000, 16000)
    assert caps.problems(P.ServoCalibration(1000, 5000, 3000, 1, 16000)) == []
    msgs = caps.problems(P.ServoCalibration(999, 5001, 3000, 1, 16001))
    assert msgs == ["min 499.5 us below the firmware's cap 500 us (GIMBAL_MIN_PULSE_US)",
                    "max 2500.5 us above the firmware's cap 2500 us (GIMBAL_MAX_PULSE_US)",
                    "max_speed 8000.5 us/s above the firmware's cap 8000 us/s "
                    "(GIMBAL_MAX_SPEED_US_S)"]
    assert P.NakCode.name(P.NakCode.CAP) == "outside the firmware's mechanical caps"


def test_hello_reply_of_another_version_decodes_its_version():
    # A protocol-1 firmware answers with the 36-byte v1 layout: the host still learns both
    # versions (and reports the mismatch) instead of failing on the length.
    v1 = bytes((1, 0, 1, 0, 3, 0, 0xFA, 0x00, 0)) + P.ServoCalibration().pack() * 3
    hr = decode_message(WireFrame(0x81, 0, v1))
    assert (hr.protocol_version, hr.fw_version, hr.servo_count) == (1, (0, 1, 0), 3)
    with pytest.raises(WireError, match="payload length 4, expected 48"):
        decode_message(WireFrame(0x81, 0, b"\x01\x00\x01\x00"))
    assert P.SetCalibration(1, P.ServoCalibration(1000, 5000, 2900, -1, 6000)).to_payload() \
        .hex(" ") == "01 e8 03 88 13 54 0b ff 70 17"


@pytest.mark.parametrize("case", VECTORS["frames"], ids=lambda c: c["name"])
def test_frame_vectors(case):
    payload, wire = bytes.fromhex(case["payload"]), bytes.fromhex(case["wire"])
    frame = WireFrame(case["type"], case["seq"], payload)
    msg = decode_message(frame)
    assert msg.to_payload() == payload
    assert encode_frame(msg, case["seq"]) == wire
    dec = FrameDecoder()
    assert dec.feed(wire) == [frame]
    # Independent check of the body: type, seq, payload, CRC little-endian.
    body = cobs_decode(wire[:-1])
    assert body[:2] == bytes((case["type"], case["seq"])) and body[2:-2] == payload
    assert int.from_bytes(body[-2:], "little") == crc_bitwise(body[:-2])


def test_vectors_cover_every_message_type():
    types = {c["type"] for c in VECTORS["frames"]}
    assert types == set(P._MESSAGES)
    assert any(0 in bytes.fromhex(c["wire"])[:-1] for c in VECTORS["frames"]) is False
    assert any("zero byte" in c["name"] for c in VECTORS["frames"])


def test_round_trip_every_message():
    msgs = [P.Hello(7), P.SetTargets((-32768, 0, 32767)), P.SetTargets((1, 2, 3), 0),
            P.SetTargets((1, 2, 3), 9, (-32768, 32767, 0)),
            P.Enable(), P.Disable(), P.Home(), P.SetCalibration(2, P.ServoCalibration()),
            P.SaveCalibration(), P.GetStatus(), P.Ping(b"\x00" * 8), P.ClearFailsafe(),
            P.SetFailsafe(60000, 60000, 2), P.PresetPulses((-32768, 0, 32767)), P.Ack(3),
            P.HelloReply(), P.Status(), P.Pong(b"x"),
            P.Nak(2, 4)]
    dec = FrameDecoder()
    for seq, m in enumerate(msgs):
        (frame,) = dec.feed(encode_frame(m, seq * 17 % 256))
        assert frame.seq == seq * 17 % 256
        assert decode_message(frame) == m


def test_precise_errors():
    body = bytearray(P.encode_body(0x08, 1, b""))
    good = body[-2] | body[-1] << 8
    body[-2:] = b"\xcd\xab"
    with pytest.raises(WireError) as exc:
        P.decode_body(bytes(body))
    assert str(exc.value) == f"bad CRC: expected 0x{good:04x}, got 0xabcd"
    with pytest.raises(WireError) as exc:
        decode_message(WireFrame(0x81, 0, bytes((P.PROTOCOL_VERSION,)) + b"\x00" * 11))
    assert str(exc.value) == "HELLO_REPLY: payload length 12, expected 48"
    with pytest.raises(WireError) as exc:
        decode_message(WireFrame(0x02, 0, b"\x00" * 7))
    assert str(exc.value) == "SET_TARGETS: payload length 7, expected 6, 8 or 14"
    with pytest.raises(WireError) as exc:
        decode_message(WireFrame(0x09, 0, b"\x00" * 9))
    assert str(exc.value) == "PING: payload length 9, expected 0..8"
    with pytest.raises(WireError) as exc:
        decode_message(WireFrame(0x42, 0, b""))
    assert str(exc.value) == "unknown message type 0x42"
    with pytest.raises(WireError, match="frame body of 3 bytes, expected at least 4"):
        P.decode_body(b"\x01\x02\x03")


def test_message_field_validation():
    with pytest.raises(ValueError, match=r"offsets_ticks\[1\]: expected an integer in \[-32768, 32767\], got 40000"):
        P.SetTargets((0, 40000, 0))
    with pytest.raises(ValueError, match="expected 3 values, got 2"):
        P.SetTargets((0, 0))
    with pytest.raises(ValueError, match="at most 8 bytes, got 9"):
        P.Ping(b"123456789")
    with pytest.raises(ValueError, match="sequence number 256"):
        encode_frame(P.GetStatus(), 256)
    with pytest.raises(ValueError, match="got True"):
        P.Hello(True)


# ---- streaming decoder ----------------------------------------------------------------------

def _wire_stream(rng: random.Random, n: int) -> tuple[bytes, list[WireFrame]]:
    frames, data = [], b""
    for seq in range(n):
        msg = rng.choice([P.GetStatus(), P.SetTargets((rng.randrange(-2000, 2000), 0, -5), 9),
                          P.Ping(bytes(rng.randrange(256) for _ in range(rng.randrange(9)))),
                          P.Status((rng.randrange(6000), 0, 0), 3, 0, 0, 0, 0, rng.randrange(2**32))])
        frames.append(WireFrame(msg.TYPE, seq % 256, msg.to_payload()))
        data += encode_frame(msg, seq % 256)
    return data, frames


def test_decoder_byte_by_byte_and_random_chunks():
    rng = random.Random(5)
    data, frames = _wire_stream(rng, 50)
    dec = FrameDecoder()
    got = [f for b in data for f in dec.feed(bytes((b,)))]
    assert got == frames
    dec = FrameDecoder()
    got, i = [], 0
    while i < len(data):
        n = rng.randrange(1, 70)
        got += dec.feed(data[i:i + n])
        i += n
    assert got == frames and dec.frames == 50 and dec.crc_errors == dec.framing_errors == 0
    assert dec.bytes_in == len(data)


def test_decoder_lone_delimiters_are_not_errors():
    dec = FrameDecoder()
    assert dec.feed(b"\x00\x00\x00") == []
    assert dec.framing_errors == 0


def test_decoder_overflow_counted_once_and_resyncs():
    dec = FrameDecoder()
    good = encode_frame(P.GetStatus(), 3)
    assert dec.feed(b"\x11" * 53) == []                 # 53 bytes may still be a frame
    errs = dec.feed(b"\x11")                            # the 54th is not
    assert errs == [WireFrameError("framing", "no delimiter within 53 bytes (frame too long)")]
    assert dec.feed(b"\x11" * 500) == []                # discarded, not counted again
    assert dec.feed(b"\x22\x00" + good) == [WireFrame(0x08, 3, b"")]
    assert dec.framing_errors == 1
    # An overlong frame ended in the same chunk.
    assert dec.feed(b"\x33" * 100 + b"\x00" + good)[1] == WireFrame(0x08, 3, b"")
    assert dec.framing_errors == 2


def test_decoder_max_body_boundary():
    dec = FrameDecoder()
    ok = P.cobs_encode(P.encode_body(0x09, 0, b"\x07" * 48)) + b"\x00"      # 52-byte body
    too_long = P.cobs_encode(P.encode_body(0x09, 0, b"\x07" * 48) + b"\x07") + b"\x00"
    assert len(ok) == 54 and isinstance(dec.feed(ok)[0], WireFrame)
    assert len(ok) + 1 <= 64            # fits one USB endpoint bank of the 32U4 with a byte spare
    assert dec.feed(too_long)[0].kind == "framing"
    # A body of 52 bytes with zeros encodes in 53 bytes too.
    zeros = P.cobs_encode(P.encode_body(0x09, 0, b"\x00" * 48)) + b"\x00"
    assert isinstance(dec.feed(zeros)[0], WireFrame)


def test_decoder_short_body_and_bad_cobs():
    dec = FrameDecoder()
    (e1,) = dec.feed(bytes.fromhex("01020300"))
    assert e1 == WireFrameError("framing", "frame body of 2 bytes, expected 4..52")
    (e2,) = dec.feed(bytes.fromhex("0511223300"))
    assert e2.kind == "framing" and "runs past the end" in e2.reason
    assert dec.framing_errors == 2 and dec.crc_errors == 0


class FlakyTransport:
    """Delivers a byte stream in random fragments, dropping, duplicating, corrupting and
    delaying (reordering whole chunks by a little) -- seeded, no global RNG."""

    def __init__(self, seed: int, p_drop=0.01, p_corrupt=0.01, p_dup=0.01, p_delay=0.05):
        self.rng = random.Random(seed)
        self.p = dict(drop=p_drop, corrupt=p_corrupt, dup=p_dup, delay=p_delay)

    def chunks(self, data: bytes):
        rng, held = self.rng, []
        i = 0
        while i < len(data):
            n = rng.randrange(1, 24)
            chunk = bytearray(data[i:i + n])
            i += n
            for k in range(len(chunk)):
                if rng.random() < self.p["corrupt"]:
                    chunk[k] ^= 1 << rng.randrange(8)
            if rng.random() < self.p["drop"]:
                del chunk[rng.randrange(len(chunk))]
            if chunk and rng.random() < self.p["dup"]:
                k = rng.randrange(len(chunk))
                chunk.insert(k, chunk[k])
            if rng.random() < self.p["delay"]:
                held.append(bytes(chunk))      # delivered after the next chunk
                continue
            yield bytes(chunk)
            while held:
                yield held.pop(0)
        yield from held


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_decoder_under_flaky_transport_accepts_only_sent_frames(seed):
    rng = random.Random(seed)
    data, frames = _wire_stream(rng, 400)
    sent = {(f.type, f.seq, f.payload) for f in frames}
    dec = FrameDecoder()
    got, errors = [], []
    for chunk in FlakyTransport(seed).chunks(data):
        for item in dec.feed(chunk):
            (got if isinstance(item, WireFrame) else errors).append(item)
    # No corrupted frame gets through; most frames do; the damage is counted.
    assert all((f.type, f.seq, f.payload) in sent for f in got)
    assert len(got) > 0.6 * len(frames)
    assert errors and dec.crc_errors + dec.framing_errors == len(errors)


def test_decoder_clean_transport_loses_nothing():
    rng = random.Random(8)
    data, frames = _wire_stream(rng, 200)
    dec = FrameDecoder()
    got = [f for c in FlakyTransport(8, 0, 0, 0, 0).chunks(data) for f in dec.feed(c)]
    assert got == frames


def check_decoder_on(chunks) -> None:
    dec = FrameDecoder()
    for c in chunks:
        for item in dec.feed(c):
            if isinstance(item, WireFrame):
                body = bytes((item.type, item.seq)) + item.payload
                assert len(body) + 2 <= P.MAX_BODY
            else:
                assert item.kind in ("framing", "crc")
        assert dec.pending <= P.MAX_ENCODED


def test_decoder_random_bytes_loop():
    """Bounded random-bytes fuzz (seeded): never raises, never holds more than a frame."""
    rng = random.Random(2024)
    for _ in range(300):
        chunks = [bytes(rng.choice((0, rng.randrange(256))) for _ in range(rng.randrange(80)))
                  for _ in range(rng.randrange(8))]
        check_decoder_on(chunks)


if given is not None:
    @settings(max_examples=300, deadline=None)
    @given(st.lists(st.binary(max_size=80), max_size=8))
    def test_decoder_fuzz_never_raises(chunks):
        check_decoder_on(chunks)

    @settings(max_examples=200, deadline=None)
    @given(st.binary(max_size=600))
    def test_cobs_fuzz_round_trip(data):
        assert cobs_decode(cobs_encode(data)) == data
