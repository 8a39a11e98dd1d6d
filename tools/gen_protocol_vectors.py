#!/usr/bin/env python3
"""Generate tests/vectors/protocol_vectors.json, the byte vectors shared by the Python side
(gimbal_vbac.link.protocol, gimbal_vbac.sim.firmware) and the C firmware core.

    python tools/gen_protocol_vectors.py            # rewrite the file
    python tools/gen_protocol_vectors.py --check    # exit 1 when the file is out of date

The scripts are written here as message sequences; their ``expect`` bytes are what
:class:`gimbal_vbac.sim.firmware.SimulatedFirmware` emits (PROTOCOL.md §8). They are not taken on
trust: tests/sim/test_sim_firmware.py decodes the expected replies and checks them against values
computed independently from the spec (slew law, counters, flags).
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
from pathlib import Path
from typing import Optional

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from gimbal_vbac.link import protocol as P  # noqa: E402
from gimbal_vbac.link.protocol import (ClearFailsafe, Disable, Enable, GetStatus, Hello,  # noqa: E402
                                       Home, Ping, PresetPulses, ResetCause, SaveCalibration,
                                       ServoCalibration, SetCalibration, SetFailsafe,
                                       SetFramePeriod, SetTargets)
from gimbal_vbac.sim.firmware import (EEPROM_BOOT_ADDR, EEPROM_SLOTS,  # noqa: E402
                                      SimulatedFirmware, encode_eeprom_record)

OUT = REPO / "tests" / "vectors" / "protocol_vectors.json"
HOLD, HOME, RELEASE = P.FailsafeAction.HOLD, P.FailsafeAction.HOME, P.FailsafeAction.RELEASE


V = P.PROTOCOL_VERSION


def raw(msg_type: int, payload: bytes = b"") -> tuple[int, bytes]:
    """A frame with an arbitrary type/payload (for NAK cases)."""
    return (msg_type, bytes(payload))


class Script:
    """Host side of one script: steps of (time, bytes); seq numbers count up by themselves."""

    def __init__(self, name: str, eeprom: str | bytes = "erased"):
        self.name = name
        self.eeprom = eeprom
        self.steps: list[dict] = []
        self.seq = 0

    def _wire(self, item, seq: Optional[int]) -> bytes:
        s = self.seq if seq is None else seq
        self.seq = (s + 1) % 256
        if isinstance(item, tuple):
            return P.encode_raw_frame(item[0], s, item[1])
        return P.encode_frame(item, s)

    def send(self, t_ms: int, *items, seq: Optional[int] = None) -> "Script":
        """Frames for messages (or raw (type, payload) tuples) sent together at ``t_ms``;
        ``seq`` sets the first sequence number (later ones follow)."""
        data = b""
        for k, item in enumerate(items):
            data += self._wire(item, seq if k == 0 else None)
        return self.bytes(t_ms, data)

    def bytes(self, t_ms: int, data: bytes) -> "Script":
        self.steps.append({"t_ms": t_ms, "host": bytes(data)})
        return self

    def frame(self, item, seq: Optional[int] = None) -> bytes:
        """Wire bytes of one frame, consuming a sequence number, without adding a step."""
        return self._wire(item, seq)

    def reset(self, cause: int = ResetCause.WATCHDOG, warm: bool = True) -> "Script":
        """A reset with this cause; warm: RAM survived (the boot id counts on), else a power
        cycle (the cold-boot counter in EEPROM counts)."""
        self.steps.append({"reset": True, "cause": int(cause), "warm": bool(warm)})
        return self

    def run(self) -> dict:
        fw = SimulatedFirmware(None if self.eeprom == "erased" else self.eeprom)
        steps = []
        for st in self.steps:
            if st.get("reset"):
                fw.reset(st["cause"], st["warm"])
                steps.append(dict(st))
                continue
            fw.advance_to(st["t_ms"])
            out = fw.receive(st["host"])
            steps.append({"t_ms": st["t_ms"], "host": st["host"].hex(), "expect": out.hex()})
        eeprom = self.eeprom if self.eeprom == "erased" else bytes(self.eeprom).hex()
        return {"name": self.name, "eeprom": eeprom, "steps": steps}


def corrupt_last_crc(wire: bytes) -> bytes:
    """Flip bits in the CRC of an encoded frame, keeping it valid COBS."""
    body = P.cobs_decode(wire[:-1])
    bad = body[:-2] + bytes((body[-2] ^ 0x5A, body[-1]))
    return P.cobs_encode(bad) + b"\x00"


def cal(min_t=1200, max_t=4800, centre=3000, direction=1, speed=12000) -> ServoCalibration:
    return ServoCalibration(min_t, max_t, centre, direction, speed)


def scripts() -> list[dict]:
    out = []

    s = Script("handshake")
    s.send(0, Hello(V))
    s.send(5, GetStatus())
    s.bytes(6, b"\x00\x00" + s.frame(Ping(b"hi")))   # lone delimiters are ignored
    s.send(7, GetStatus())
    out.append(s)

    s = Script("hello_version_mismatch")
    s.send(0, Hello(V + 1))
    s.send(1, SetTargets((100, 0, 0)))
    s.send(2, Enable())
    s.send(3, Home())
    s.send(4, GetStatus(), Ping(b"\x01"), Disable())   # not version-gated
    s.send(5, raw(P.SetTargets.TYPE, b"\x00" * 7))      # version is checked before length
    s.send(6, Hello(V))
    s.send(7, Enable())
    s.send(8, raw(P.Hello.TYPE, b"\x01\xaa\xbb"))       # longer HELLO: answered
    s.send(9, raw(P.Hello.TYPE, b""))                   # empty HELLO: NAK length
    s.send(10, GetStatus())
    out.append(s)

    s = Script("enable_set_targets_slew")
    s.send(0, Hello(V), Enable())
    s.send(1, SetTargets((1000, -1000, 100)))
    s.send(18, GetStatus())          # no period update yet: still centre
    s.send(19, GetStatus())          # the pulse of the period starting at 20 was computed at 19
    s.send(20, GetStatus())          # (before these bytes): one step of 240 ticks
    s.send(45, GetStatus())          # updates at 19, 39
    s.send(100, GetStatus())         # updates at 19..99: 1000 reached in the 5th
    s.send(101, SetTargets((-500, 0, 0)))
    s.send(160, GetStatus())
    s.send(230, GetStatus())
    out.append(s)

    s = Script("enable_disable_keeps_pulse")
    s.send(0, Hello(V), Enable(), SetTargets((1000, 1000, -1000)))
    s.send(41, Disable())            # updates at 19 and 39 ran: 480 ticks
    s.send(100, GetStatus())         # disabled: no pulse updates
    s.send(101, Enable())            # targets := commanded pulses
    s.send(150, GetStatus())         # nothing moves
    s.send(151, SetTargets((0, 0, 0)))
    s.send(180, GetStatus())
    out.append(s)

    s = Script("max_step")
    s.send(0, Hello(V), Enable(), SetTargets((1000, -1000, 1000), 50))
    s.send(60, GetStatus())          # 3 updates (19, 39, 59) x 50
    s.send(61, SetTargets((1000, -1000, 1000)))          # no max_step: speed limit only
    s.send(80, GetStatus())
    s.send(81, SetTargets((1000, -1000, 1000), 0))       # 0 = no extra limit
    s.send(100, GetStatus())
    s.send(101, SetTargets((-1000, 1000, -1000), 1000))  # above the speed limit: 240 applies
    s.send(120, GetStatus())
    s.send(121, SetTargets((-1000, 1000, -1000), 7))
    s.send(140, GetStatus())
    s.send(141, Home())              # HOME clears the per-setpoint max_step
    s.send(160, GetStatus())
    out.append(s)

    s = Script("set_targets_rate_extrapolation")
    s.send(0, Hello(V), SetCalibration(2, cal(direction=-1)), Enable())
    s.send(5, SetTargets((0, 0, 100), 0, (1000, -1001, 500)))
    s.send(6, GetStatus())           # at receipt: offsets only
    s.send(20, GetStatus())          # pulse of 20 (computed at 19): dt 15: +15, trunc(-15.015)
                                     # = -15, trunc(7.5) = 7
    s.send(40, GetStatus())          # dt 35
    s.send(60, GetStatus())          # dt 55
    s.send(80, GetStatus())          # dt 75 -> capped at 60
    s.send(100, GetStatus())         # still capped
    s.send(101, SetTargets((1790, 0, 0), 0, (1000, 0, 0)))   # target 4790, in range ...
    s.send(102, GetStatus())
    s.send(121, GetStatus())         # ... pulse of 120: dt 19: 4809 -> clamped 4800, at limit
    s.send(122, SetTargets((0, 0, 0), 10, (-2000, 2000, 0)))  # rate with max_step
    s.send(160, GetStatus())
    s.send(161, SetTargets((-300, 0, 0), 0, (32767, 0, 0)), seq=s.seq - 2)   # stale: ignored
    s.send(162, Home(), seq=15)      # HOME (in order after 14): no rate any more
    s.send(240, GetStatus())
    out.append(s)

    s = Script("rate_stops_at_failsafe_and_bad_lengths")
    s.send(0, Hello(V), SetFailsafe(50, 1000, HOLD), Enable())
    s.send(1, SetTargets((0, 0, 0), 0, (-3000, 3000, 1000)))
    s.send(100, GetStatus())         # latched at the check at 59 (silence 58): the rate no longer
                                     # moves the targets; the pulses of 20 and 40 had moved
    s.send(200, GetStatus())
    s.send(201, raw(P.SetTargets.TYPE, b"\x00" * 10), raw(P.SetTargets.TYPE, b"\x00" * 12),
           raw(P.SetTargets.TYPE, b"\x00" * 13), raw(P.SetTargets.TYPE, b"\x00" * 15))
    out.append(s)

    s = Script("clamp_at_limit_direction")
    s.send(0, Hello(V), SetCalibration(2, cal(direction=-1)), Enable())
    s.send(1, SetTargets((2000, -32768, 500)))
    s.send(2, GetStatus())           # at-limit flags at once (targets clamped)
    s.send(200, GetStatus())         # 10 updates: 4800 / 1200 reached, servo 2 at 2500
    s.send(201, SetTargets((32767, 0, -32768)))
    s.send(202, GetStatus())
    s.send(203, SetTargets((0, 0, 0)))
    s.send(204, GetStatus())         # flags cleared
    out.append(s)

    s = Script("sequence_dropped_out_of_order")
    s.send(0, Hello(V), seq=0)
    s.send(1, Enable())                               # seq 1
    s.send(2, SetTargets((100, 0, 0)), seq=2)
    s.send(3, SetTargets((300, 0, 0)), seq=5)         # 3, 4 lost: dropped += 2
    s.send(4, SetTargets((-900, 0, 0)), seq=4)        # stale: ignored, out_of_order += 1
    s.send(5, SetTargets((-900, 0, 0)), seq=5)        # duplicate: ignored, out_of_order += 1
    s.send(6, Ping(b"\x03"), seq=3)                   # stale but not a setpoint: answered
    s.send(7, GetStatus(), seq=6)                     # in order after the newest (5)
    s.send(40, GetStatus())                           # seq 7: pulse went to +300, not -900
    s.send(41, GetStatus(), seq=7 + 128)              # d = 128: dropped += 127
    s.send(42, GetStatus(), seq=(135 + 129) % 256)    # d = 129: out of order
    s.send(43, GetStatus(), seq=255)                  # d = 120 from 135: dropped += 119
    s.send(44, GetStatus(), seq=0)                    # wraps 255 -> 0: in order
    s.send(45, Hello(V), seq=77)                      # HELLO restarts the tracking
    s.send(46, GetStatus(), seq=78)
    out.append(s)

    s = Script("sequence_first_frame_after_reset")
    s.send(0, GetStatus(), seq=200)                   # first frame: in order whatever its seq
    s.send(1, GetStatus(), seq=201)
    s.reset()
    s.send(0, GetStatus(), seq=9)
    s.send(1, GetStatus(), seq=10)
    out.append(s)

    s = Script("crc_and_framing_errors_resync")
    s.send(0, Hello(V), Enable())
    s.bytes(1, corrupt_last_crc(s.frame(GetStatus())))                 # CRC error, no reply
    s.bytes(2, corrupt_last_crc(s.frame(SetTargets((1000, 0, 0)))))   # never applied
    s.send(3, GetStatus())
    s.bytes(4, bytes.fromhex("01020300"))          # decodes to 2 bytes: too short
    s.bytes(5, bytes.fromhex("0511223300"))        # COBS code runs past the end
    s.bytes(6, b"\x11" * 60 + b"\x00" + s.frame(GetStatus()))  # overlong, then resync
    s.bytes(7, b"\x22" * 30)                       # overflow spanning two steps ...
    s.bytes(8, b"\x22" * 30)
    s.bytes(9, b"\x22" * 5 + b"\x00" + s.frame(GetStatus()))   # ... counted once
    s.bytes(10, b"\x33\x44" + s.frame(GetStatus()))  # junk glued to a frame: that frame is lost
    s.bytes(11, b"\x00" + s.frame(GetStatus()))      # a leading 0x00 flushes: answered
    whole = s.frame(Ping(b"frag"))
    s.bytes(12, whole[:3])                          # a frame split over two reads
    s.bytes(13, whole[3:])
    s.bytes(14, P.cobs_encode(P.encode_body(P.Ping.TYPE, s.seq, b"\x07" * 48)) + b"\x00")
    s.seq += 1                                       # 52-byte body: accepted, NAK length
    s.bytes(15, P.cobs_encode(P.encode_body(P.Ping.TYPE, s.seq, b"\x07" * 48)
                              + b"\x07") + b"\x00")  # 53-byte body: framing error
    s.seq += 1
    s.send(16, GetStatus())
    s.send(60, GetStatus())                          # the corrupt SET_TARGETS moved nothing
    out.append(s)

    s = Script("failsafe_hold_latched_then_clear")
    s.send(0, Hello(V), Enable())
    s.send(10, SetTargets((1500, -1500, 1000), 50))
    s.send(300, GetStatus())         # failsafe at the check at 279 (silence 269; 249 at 259):
                                     # 13 updates of 50 ran (19..259)
    s.send(301, SetTargets((0, 0, 0)))
    s.send(302, Enable(), Home())
    s.send(303, Disable())
    s.send(304, Enable())            # still latched across DISABLE
    s.send(305, GetStatus())
    s.send(306, ClearFailsafe())
    s.send(307, GetStatus())
    s.send(308, Enable())
    s.send(309, SetTargets((0, 0, 0)))
    s.send(325, GetStatus())         # update at 319: one full-speed step from the held pulses
    s.send(345, GetStatus())
    out.append(s)

    s = Script("failsafe_boundary")
    s.send(0, Hello(V))
    s.send(1000, GetStatus())        # disabled: the failsafe is not armed
    s.send(1000, Enable())
    s.send(1249, GetStatus())        # 249 ms of silence: not yet (and the timer restarts)
    s.send(1498, GetStatus())        # 249 ms again
    s.send(1748, GetStatus())        # exactly 250 ms: the check at t runs before the bytes
    s.send(1800, ClearFailsafe(), GetStatus())
    out.append(s)

    s = Script("failsafe_home_quarter_speed")
    s.send(0, Hello(V), SetFailsafe(100, 100, HOME), Enable())
    s.send(1, SetTargets((1000, -1000, 0)))
    s.send(90, Ping())               # keep-alive; 1000 reached at the update at 99
    s.send(250, GetStatus())         # failsafe at the check at 199 (silence 109); 60 ticks per
                                     # period home: updates at 199, 219, 239
    s.send(400, GetStatus())
    s.send(401, ClearFailsafe())
    s.send(450, GetStatus())         # targets = pulses: nothing moves
    s.send(451, SetTargets((0, 0, 0)))
    s.send(481, GetStatus())
    out.append(s)

    s = Script("failsafe_two_stage_release")
    s.send(0, Hello(V), SetFailsafe(100, 300, RELEASE), Enable(), SetTargets((200, 0, -200)))
    s.send(60, Ping())               # silence restarts at 60
    s.send(200, GetStatus())         # stage 1 at the check at 179 (silence 119): latched, holding
    s.send(499, GetStatus())         # 299 ms of silence: the host is back, no release
    s.send(799, GetStatus())         # exactly 300 ms: stage 2, released before the bytes
    s.send(800, ClearFailsafe(), GetStatus())
    out.append(s)

    s = Script("failsafe_two_stage_home")
    s.send(0, Hello(V), SetFailsafe(100, 200, HOME), Enable())
    s.send(1, SetTargets((1000, -1000, 0)))
    s.send(290, GetStatus())         # held from the check at 119, home from 219: 4 steps of 60
    s.send(291, ClearFailsafe())
    s.send(340, GetStatus())         # cleared: targets = pulses, nothing moves
    out.append(s)

    s = Script("failsafe_release")
    s.send(0, Hello(V), SetFailsafe(50, 50, RELEASE), Enable(), SetTargets((200, 0, -200)))
    s.send(100, GetStatus())         # released at the check at 59: disabled, pulse kept
    s.send(101, SetTargets((0, 0, 0)))
    s.send(102, ClearFailsafe())
    s.send(103, SetTargets((0, 0, 0)))   # still disabled
    s.send(104, Enable(), SetTargets((0, 0, 0)))
    s.send(125, GetStatus())
    out.append(s)

    s = Script("set_calibration_validation")
    s.send(0, Hello(V))
    s.send(1, SetCalibration(3, cal()))                       # servo out of range
    s.send(2, SetCalibration(0, cal(min_t=999)))             # below the cap of 500 us: NAK 7
    s.send(3, SetCalibration(0, cal(max_t=5001)))            # above the cap of 2500 us: NAK 7
    s.send(4, SetCalibration(0, cal(centre=1200)))            # centre == min
    s.send(5, SetCalibration(0, cal(centre=4800)))            # centre == max
    s.send(6, SetCalibration(0, cal(min_t=3000, centre=2000)))  # min > centre
    s.send(7, SetCalibration(0, cal(direction=0)))
    s.send(8, SetCalibration(0, cal(direction=2)))
    s.send(9, SetCalibration(0, cal(speed=0)))
    s.send(10, raw(P.SetCalibration.TYPE, SetCalibration(0, cal()).to_payload()[:9]))
    s.send(11, raw(P.SetCalibration.TYPE, SetCalibration(0, cal()).to_payload() + b"\x00"))
    s.send(12, SetCalibration(0, cal(min_t=1000, max_t=5000, centre=2999, speed=1)))  # the caps
    s.send(13, SetCalibration(2, cal(min_t=3200, max_t=4000, centre=3500, direction=-1)))
    s.send(14, Hello(V), GetStatus())                         # disabled: pulse kept at 3000
    s.send(15, SetFailsafe(19, 3000, HOLD), SetFailsafe(250, 60001, HOLD),
           SetFailsafe(250, 3000, 3), SetFailsafe(300, 299, HOLD),   # release_ms < hold_ms
           raw(P.SetFailsafe.TYPE, b"\xfa\x00\xb8\x0b"))
    s.send(16, SetFailsafe(20, 20, RELEASE), SetFailsafe(60000, 60000, HOME), Hello(V))
    out.append(s)

    s = Script("mechanical_caps_nak")
    s.send(0, Hello(V))
    s.send(1, SetCalibration(0, cal(speed=16001)))            # faster than 8000 us/s: NAK 7
    s.send(2, SetCalibration(0, cal(speed=65535)))            # no way to switch the limit off
    s.send(3, SetCalibration(0, cal(speed=0)))                # nor by 0: NAK 3
    s.send(4, SetCalibration(1, cal(min_t=500, max_t=5200)))  # the v2 protocol range: NAK 7
    s.send(5, SetCalibration(3, cal(speed=20000)))            # servo index first: NAK 3
    s.send(6, SetCalibration(0, cal(min_t=3000, centre=2000, max_t=5500)))  # values first: 3
    s.send(7, SetCalibration(2, cal(min_t=1000, max_t=5000, speed=16000)))  # at the caps: ACK
    s.send(8, Hello(V), Enable(), SetTargets((-32768, 0, 32767)))
    s.send(200, GetStatus())         # servo 2 at 5000 = the cap; the NAKed ones kept defaults
    out.append(s)

    s = Script("set_calibration_reclamps_while_enabled")
    s.send(0, Hello(V), Enable(), SetTargets((0, 1000, 0)))
    s.send(100, GetStatus())                                  # servo 1 at 4000
    s.send(101, SetCalibration(1, cal(max_t=3800, speed=3000)))  # only the target is clamped
    s.send(102, GetStatus())                                  # pulse still 4000: no jump
    s.send(125, GetStatus())                                  # update at 119, 60 ticks: 3940
    s.send(185, GetStatus())                                  # 3880, 3820, 3800: in range
    s.send(186, SetCalibration(1, cal(speed=1000)), SetTargets((0, -1000, 0)))
    s.send(245, GetStatus())                                  # 20 ticks per period
    out.append(s)

    s = Script("set_calibration_disabled_then_enable_slews_in")
    s.send(0, Hello(V), Enable(), SetTargets((-1000, 0, 0)))
    s.send(100, Disable(), GetStatus())                       # servo 0 at 2000, disabled
    s.send(101, SetCalibration(0, cal(min_t=2400, speed=3000)))
    s.send(102, Enable(), GetStatus())                        # target 2400, pulse still 2000
    s.send(125, GetStatus())                                  # 2060: slew-limited
    s.send(245, GetStatus())                                  # 2400 reached
    out.append(s)

    s = Script("save_calibration_then_reset")
    s.send(0, Hello(V))
    s.send(1, SetCalibration(1, cal(1000, 5000, 2900, -1, 6000)), SetFailsafe(500, 4000, HOME))
    s.send(2, SaveCalibration(), GetStatus())                 # flags: calibration from EEPROM
    s.send(3, Enable(), SetTargets((100, 100, 100)))
    s.send(50, GetStatus())
    s.reset(ResetCause.WATCHDOG)                              # watchdog: boot id 1
    s.send(0, Hello(V), seq=0)
    s.send(5, GetStatus())                                    # centre pulses, disabled
    s.reset(ResetCause.POWER_ON, warm=False)                  # power cycle: boot id 0x100
    s.send(0, Hello(V), GetStatus(), seq=0)
    out.append(s)

    good = encode_eeprom_record((cal(1100, 4900, 3100, 1, 9000), cal(), cal(1000, 5000, 2000, -1, 400)),
                                1000, 2000, RELEASE, 10, seq=1)
    s = Script("eeprom_valid_record", eeprom=good)
    s.send(0, Hello(V), GetStatus())                          # period 10 from the record
    s.send(1, SetFailsafe(250, 3000, HOLD), SaveCalibration())   # into slot B, seq 2
    s.reset(ResetCause.EXTERNAL)
    s.send(0, Hello(V))                                       # slot B loaded: hold 250 ms
    out.append(s)

    cal_b = (cal(1300, 4700, 3000, -1, 5000),) * 3
    def image(a: bytes = b"", b: bytes = b"") -> bytes:
        img = bytearray(b"\xff" * (EEPROM_SLOTS[1] + 40))
        img[EEPROM_SLOTS[0]:EEPROM_SLOTS[0] + len(a)] = a
        img[EEPROM_SLOTS[1]:EEPROM_SLOTS[1] + len(b)] = b
        return bytes(img)
    rec_a5 = encode_eeprom_record((cal(),) * 3, 300, 3000, HOLD, 20, seq=5)
    rec_b6 = encode_eeprom_record(cal_b, 400, 3000, HOME, 5, seq=6)
    s = Script("eeprom_ab_newer_slot_b", eeprom=image(rec_a5, rec_b6))
    s.send(0, Hello(V))                                       # B (seq 6) is the newer one
    s.send(1, SetFailsafe(500, 3000, HOLD), SaveCalibration())   # so A is written, seq 7
    s.reset(ResetCause.POWER_ON, warm=False)
    s.send(0, Hello(V))                                       # A (seq 7) now: hold 500 ms
    out.append(s)

    s = Script("eeprom_ab_sequence_wraps",
               eeprom=image(encode_eeprom_record((cal(),) * 3, 300, 3000, HOLD, 20, seq=0xFFFF),
                            encode_eeprom_record(cal_b, 400, 3000, HOME, 5, seq=0)))
    s.send(0, Hello(V))                                       # seq 0 is newer than 0xFFFF: B
    out.append(s)

    torn = bytearray(encode_eeprom_record(cal_b, 400, 3000, HOME, 5, seq=6))
    torn[20:] = b"\xff" * (len(torn) - 20)                    # a save cut short by a reset
    s = Script("eeprom_ab_interrupted_save_keeps_previous", eeprom=image(rec_a5, bytes(torn)))
    s.send(0, Hello(V), GetStatus())                          # A (seq 5) in force
    s.send(1, SaveCalibration())                              # B again (not the valid one), seq 6
    s.reset(ResetCause.WATCHDOG)
    s.send(0, Hello(V))
    out.append(s)

    s = Script("eeprom_ab_saves_alternate")
    s.send(0, Hello(V), SetCalibration(0, cal(1100, 4900, 3000, 1, 9000)), SaveCalibration())
    s.send(1, SetCalibration(0, cal(1300, 4700, 3000, 1, 9000)), SaveCalibration())
    s.send(2, SetFailsafe(600, 3000, HOLD), SaveCalibration())   # A, B, A: seq 1, 2, 3
    s.reset(ResetCause.EXTERNAL)
    s.send(0, Hello(V))                                       # seq 3 (A): hold 600 ms
    out.append(s)

    s = Script("eeprom_record_outside_caps_defaults",
               eeprom=image(encode_eeprom_record((cal(), cal(800, 5200, 3000, 1, 12000), cal()),
                                                 250, 3000, HOLD, 20, seq=1)))
    s.send(0, Hello(V))                                       # a v2-valid range: not loaded
    out.append(s)

    s = Script("eeprom_record_bad_period_defaults",
               eeprom=image(encode_eeprom_record((cal(),) * 3, 250, 3000, HOLD, 2, seq=1)))
    s.send(0, Hello(V))
    out.append(s)

    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0x01
    s = Script("eeprom_bad_crc_defaults", eeprom=bytes(bad_crc))
    s.send(0, Hello(V), GetStatus())
    out.append(s)

    bad_val = encode_eeprom_record((cal(), cal(1200, 4800, 4800, 1, 12000), cal()), 250, 3000,
                                   HOLD, 20)
    s = Script("eeprom_invalid_values_defaults", eeprom=bad_val)
    s.send(0, Hello(V))
    out.append(s)

    bad_fs = encode_eeprom_record((cal(),) * 3, 500, 499, HOLD, 20)  # release_ms < hold_ms
    s = Script("eeprom_invalid_failsafe_defaults", eeprom=bad_fs)
    s.send(0, Hello(V))
    out.append(s)

    v1 = struct.pack("<HB", 0x4756, 1) + b"".join(c.pack() for c in (cal(1100, 4900, 3100, 1, 9000),) * 3) \
        + struct.pack("<HB", 250, HOLD)
    v1 += struct.pack("<H", P.crc16_ccitt_false(v1))
    s = Script("eeprom_v1_record_defaults", eeprom=v1)      # record of protocol 1: not loaded
    s.send(0, Hello(V))
    out.append(s)

    v2 = struct.pack("<HB", 0x4756, 2) + b"".join(c.pack() for c in (cal(1100, 4900, 3100, 1, 9000),) * 3) \
        + struct.pack("<HHB", 250, 3000, HOLD)
    v2 += struct.pack("<H", P.crc16_ccitt_false(v2))
    s = Script("eeprom_v2_record_defaults", eeprom=v2)      # firmware 0.2.x's record: defaults
    s.send(0, Hello(V))
    out.append(s)

    bad_magic = bytearray(good)
    bad_magic[0] ^= 0xFF
    bad_magic[-2:] = struct.pack("<H", P.crc16_ccitt_false(bytes(bad_magic[:-2])))
    s = Script("eeprom_bad_magic_defaults", eeprom=bytes(bad_magic))
    s.send(0, Hello(V))
    out.append(s)

    s = Script("ping_pong")
    s.send(0, Ping(), Ping(b"\x00\x01\x00\xff\x00\x00\x00\x00"))
    s.send(1, raw(P.Ping.TYPE, b"123456789"))                 # 9 bytes: NAK length
    out.append(s)

    s = Script("unknown_type_nak")
    s.send(0, raw(0x00), raw(0x0E), raw(0x7F, b"\x01\x02"))
    s.send(1, raw(0x80, b"\x01"), raw(0x88), raw(0xFF))       # firmware-to-host types
    out.append(s)

    s = Script("bad_length_nak")
    s.send(0, Hello(V))
    s.send(1, raw(P.Enable.TYPE, b"\x00"), raw(P.Disable.TYPE, b"\x00"),
           raw(P.Home.TYPE, b"\x00\x00"), raw(P.GetStatus.TYPE, b"\x01"),
           raw(P.SaveCalibration.TYPE, b"\x01"), raw(P.ClearFailsafe.TYPE, b"\x01"))
    s.send(2, raw(P.SetTargets.TYPE, b"\x00" * 5), raw(P.SetTargets.TYPE, b"\x00" * 7),
           raw(P.SetTargets.TYPE, b"\x00" * 9), raw(P.SetFailsafe.TYPE, b"\xfa\x00\x00\x00"))
    s.send(3, Enable(), raw(P.SetTargets.TYPE, b"\x00" * 7), GetStatus())  # length before state
    out.append(s)

    s = Script("state_nak_and_home")
    s.send(0, Hello(V), SetTargets((100, 0, 0)), Home(), ClearFailsafe())
    s.send(1, Enable(), SetTargets((600, -600, 300)))
    s.send(60, GetStatus())
    s.send(61, Home())
    s.send(100, GetStatus())
    s.send(101, Enable(), Enable())  # ENABLE while enabled: ACK, targets = pulses
    out.append(s)

    s = Script("version_gate_needs_hello")
    s.send(0, Enable(), Home(), SetTargets((100, 0, 0)))      # no HELLO since reset: NAK 5
    s.send(1, GetStatus(), Ping(b"\x02"), Disable())          # not version-gated
    s.send(2, Hello(V), Enable(), SetTargets((100, 0, 0)))
    s.reset(ResetCause.WATCHDOG)
    s.send(0, Enable())                                       # again after every reset
    s.send(1, Hello(V), Enable(), GetStatus())
    out.append(s)

    s = Script("boot_identity")
    s.send(0, Hello(V), GetStatus())                          # power-on, first cold boot: id 0
    s.reset(ResetCause.EXTERNAL)
    s.send(0, Hello(V), GetStatus())                          # warm: id 1, reset pin
    s.reset(ResetCause.WATCHDOG)
    s.send(0, Hello(V))                                       # id 2, watchdog
    s.reset(ResetCause.POWER_ON, warm=False)
    s.send(0, Hello(V), GetStatus())                          # cold: id 0x0100, power-on
    s.reset(ResetCause.BOOTLOADER)
    s.send(0, Hello(V))                                       # id 0x0101, through the bootloader
    s.reset(ResetCause.UPLOAD)
    s.send(0, Hello(V))                                       # id 0x0102, 1200-baud touch
    s.reset(ResetCause.UNKNOWN)
    s.send(0, Hello(V))                                       # id 0x0103
    s.reset(ResetCause.BROWN_OUT, warm=False)
    s.send(0, Hello(V))                                       # id 0x0200
    out.append(s)

    boot_ff = bytearray(b"\xff" * (EEPROM_BOOT_ADDR + 1))
    boot_ff[EEPROM_BOOT_ADDR] = 0xFE
    s = Script("boot_identity_cold_counter_wraps", eeprom=bytes(boot_ff))
    s.send(0, Hello(V))                                       # 0xFE + 1: id 0xFF00
    s.reset(ResetCause.POWER_ON, warm=False)
    s.send(0, Hello(V))                                       # wraps: id 0x0000
    out.append(s)

    s = Script("lead_next_pulse")
    s.send(0, Hello(V), Enable())
    s.send(18, SetTargets((100, 0, 0)))  # before the update at 19: in the pulse starting at 20
    s.send(19, GetStatus())              # 3100; next period start in 1 ms
    s.send(39, SetTargets((-100, 0, 0)))  # at 39 the pulse of 40 is computed already: missed
    s.send(39, GetStatus())              # still 3100; next start 40
    s.send(40, GetStatus())              # next start 60
    s.send(59, GetStatus())              # the pulse of 60: 2900
    out.append(s)

    s = Script("frame_period")
    s.send(0, Hello(V), SetFramePeriod(2), SetFramePeriod(21),   # outside 3..20: NAK 3
           raw(SetFramePeriod.TYPE), raw(SetFramePeriod.TYPE, b"\x05\x00"))   # length: NAK 2
    s.send(5, SetFramePeriod(3), Enable())   # 333 Hz from the pulse starting at 20 on
    s.send(6, SetTargets((1000, -1000, 0)))  # 12000 ticks/s: 36 ticks per 3 ms period
    s.send(18, GetStatus())                  # nothing computed since: centre, next start 20
    s.send(19, GetStatus())                  # one step; periods start at 20, 23, 26, ...
    s.send(25, GetStatus())                  # updates at 19, 22; next start 26
    s.send(50, GetStatus())                  # 11 updates (19, 22, ..., 49)
    s.send(51, SetFramePeriod(20))           # from the pulse of 53 on (computed at 52)
    s.send(52, GetStatus())                  # that update already used 20 ms: 240 ticks
    s.send(80, GetStatus())                  # update at 72 (the period starting at 73)
    s.send(81, SaveCalibration())            # the period is in the record
    s.reset(ResetCause.POWER_ON, warm=False)
    s.send(0, Hello(V), GetStatus())         # 20 ms, from EEPROM
    out.append(s)

    s = Script("get_status_stamp_echo")
    s.send(0, GetStatus(0xDEADBEEF), GetStatus(0), GetStatus())   # echoed, 0, 0
    s.send(1, raw(GetStatus.TYPE, b"\x01"), raw(GetStatus.TYPE, b"\x01\x02\x03"),
           raw(GetStatus.TYPE, b"\x01\x02\x03\x04\x05"))       # other lengths: NAK 2
    s.send(7, GetStatus(0x12345678))
    out.append(s)

    # PRESET_PULSES (firmware 0.4.0): re-arming where the servos are, not at the centres
    s = Script("preset_while_disabled_then_enable")
    s.send(0, Hello(V), PresetPulses((400, -300, 100)))      # disabled: ACK
    s.send(1, GetStatus())           # pulses and targets set at once, nothing output
    s.send(50, GetStatus())          # updates at 19, 39 ran disabled: unchanged
    s.send(51, Enable())             # starts from the preset pulses ...
    s.send(100, GetStatus())         # ... and moves nothing (updates 59, 79, 99)
    s.send(101, Disable())
    s.send(102, PresetPulses((-1000, 1000, 0)))
    s.send(103, Enable(), SetTargets((0, 0, 0)))   # a setpoint right after ENABLE ...
    s.send(104, GetStatus())
    s.send(120, GetStatus())         # ... is approached slew-limited from the preset (update 119)
    s.send(200, GetStatus())
    out.append(s)

    s = Script("preset_refused_while_enabled_or_latched")
    s.send(0, PresetPulses((100, 0, 0)))                      # no HELLO yet: NAK 5
    s.send(1, Hello(V), Enable(), SetTargets((500, 0, 0)))
    s.send(2, PresetPulses((-800, 0, 0)))                     # enabled: NAK 4
    s.send(3, raw(PresetPulses.TYPE, b"\x00" * 5), raw(PresetPulses.TYPE, b"\x00" * 7))  # NAK 2
    s.send(40, GetStatus())          # the refused preset moved nothing: 2 steps towards 3500
    s.send(320, GetStatus())         # silence from 40: latched at the check at 299 (259 ms)
    s.send(321, Disable())           # the latch stays across DISABLE
    s.send(322, PresetPulses((0, 0, 0)))                      # latched: NAK 4
    s.send(323, ClearFailsafe())
    s.send(324, PresetPulses((0, 0, 0)))                      # disabled, not latched: ACK
    s.send(325, GetStatus())
    out.append(s)

    s = Script("preset_out_of_range_clamped")
    s.send(0, Hello(V), SetCalibration(1, cal(1000, 5000, 2500, 1, 12000)),
           SetCalibration(2, cal(1300, 4700, 3000, -1, 12000)))
    s.send(1, PresetPulses((32767, -32768, -1500)))           # 4800 (max), 1000 (max/cap), 4500
    s.send(2, GetStatus())           # at-limit flags of servos 0 and 1, as SET_TARGETS sets them
    s.send(3, Enable())              # ENABLE (targets := pulses) clears them
    s.send(4, GetStatus())
    s.send(60, GetStatus())          # nothing moves
    out.append(s)

    s = Script("preset_after_reset")
    s.send(0, Hello(V), Enable(), SetTargets((1000, -600, 200)))
    s.send(200, GetStatus())         # the servos reached (4000, 2400, 3200)
    s.reset(ResetCause.WATCHDOG)     # the port stays open; the firmware is back at the centres
    s.send(0, Hello(V), GetStatus())
    s.send(1, PresetPulses((1000, -600, 200)))                # the host's last setpoint
    s.send(2, GetStatus())
    s.send(3, Enable())
    s.send(100, GetStatus())         # no jump to the centres: nothing moved
    s.send(101, SetTargets((0, 0, 0)))
    s.send(120, GetStatus())         # one slew step from the preset pulses (update 119)
    out.append(s)

    s = Script("uptime_long_run")
    s.send(0, Hello(V))
    s.send(123457, GetStatus())
    out.append(s)

    return [x.run() for x in out]


def frames() -> list[dict]:
    cases = [
        (f"HELLO v{V}", Hello(V), 0),
        ("SET_TARGETS", SetTargets((1000, -1000, 0)), 1),
        ("SET_TARGETS with max_step", SetTargets((-32768, 32767, 256), 40), 2),
        ("SET_TARGETS with max_step and rate", SetTargets((100, -200, 0), 0, (12000, -32768, 7)),
         2),
        ("ENABLE", P.Enable(), 3),
        ("DISABLE", P.Disable(), 4),
        ("HOME", P.Home(), 5),
        ("SET_CALIBRATION", SetCalibration(1, cal(1000, 5000, 2900, -1, 6000)), 6),
        ("SAVE_CALIBRATION", SaveCalibration(), 7),
        ("GET_STATUS", GetStatus(), 8),
        ("PING empty", Ping(), 9),
        ("PING 8 bytes with zeros", Ping(b"\x00\x01\x02\x00\x00\xfe\xff\x00"), 10),
        ("CLEAR_FAILSAFE", ClearFailsafe(), 11),
        ("SET_FAILSAFE", SetFailsafe(250, 3000, HOME), 12),
        ("SET_FRAME_PERIOD", SetFramePeriod(3), 13),
        ("GET_STATUS with stamp", GetStatus(0x01020304), 14),
        ("PRESET_PULSES", PresetPulses((400, -300, -32768)), 15),
        ("ACK", P.Ack(P.Enable.TYPE), 3),
        ("HELLO_REPLY defaults", SimulatedFirmware().hello_reply(), 0),
        ("HELLO_REPLY boot id and caps",
         P.HelloReply(V, (0, 3, 0), 3, 0x05, 300, 600, HOME, (cal(1100, 4900, 3100, -1, 9000),) * 3,
                      5, 0x0203, ResetCause.WATCHDOG, P.Caps(1200, 4800, 10000)), 0),
        ("STATUS", P.Status((3240, 2760, 3100), 0x8D, 1, 2, 3, 4, 123456, 1999, 17, 20, 0x0102,
                            ResetCause.BOOTLOADER, 7, 0xCAFEF00D), 8),
        ("NAK cap", P.Nak(P.SetCalibration.TYPE, P.NakCode.CAP), 6),
        ("PONG", P.Pong(b"hi"), 9),
        ("NAK", P.Nak(P.SetTargets.TYPE, P.NakCode.STATE), 255),
    ]
    out = []
    for name, msg, seq in cases:
        out.append({"name": name, "type": msg.TYPE, "seq": seq, "payload": msg.to_payload().hex(),
                    "wire": P.encode_frame(msg, seq).hex()})
    # A CRC with a zero byte exercises COBS at the end of the body.
    for seq in range(256):
        body = P.encode_body(P.GetStatus.TYPE, seq, b"")
        if 0 in body[2:]:
            out.append({"name": "GET_STATUS, CRC with a zero byte", "type": P.GetStatus.TYPE,
                        "seq": seq, "payload": "",
                        "wire": P.encode_frame(GetStatus(), seq).hex()})
            break
    return out


def crc_vectors() -> list[dict]:
    datas = [b"123456789", b"", b"\x00", b"\xff", b"\x01\x00\x01", bytes(range(32))]
    return [{"data": d.hex(), "crc": f"{P.crc16_ccitt_false(d):04x}"} for d in datas]


def cobs_vectors() -> list[dict]:
    datas = [b"", b"\x00", b"\x00\x00", b"\x11\x22\x00\x33", b"\x11\x22\x33\x44",
             b"\x11\x00\x00\x00", bytes(range(1, 255)), bytes(range(0, 255)),
             bytes(range(1, 256)), bytes(range(2, 256)) + b"\x00", b"\x01" * 254 + b"\x00"]
    return [{"decoded": d.hex(), "encoded": P.cobs_encode(d).hex()} for d in datas]


def render() -> str:
    """The vectors file as text: one entry or step per line, so diffs stay readable."""
    def dumps(x) -> str:
        return json.dumps(x, separators=(", ", ": "))

    lines = ["{", f'  "protocol_version": {P.PROTOCOL_VERSION},']
    for key, items in (("crc", crc_vectors()), ("cobs", cobs_vectors()), ("frames", frames())):
        lines.append(f'  "{key}": [')
        lines += [f"    {dumps(it)}," for it in items]
        lines[-1] = lines[-1].rstrip(",")
        lines.append("  ],")
    lines.append('  "scripts": [')
    scr = scripts()
    for k, sc in enumerate(scr):
        lines.append(f'    {{"name": {dumps(sc["name"])}, "eeprom": {dumps(sc["eeprom"])}, '
                     f'"steps": [')
        lines += [f"      {dumps(st)}," for st in sc["steps"]]
        lines[-1] = lines[-1].rstrip(",")
        lines.append("    ]}" + ("," if k < len(scr) - 1 else ""))
    lines.append("  ]")
    lines.append("}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only check that the file is current")
    ap.add_argument("--out", default=str(OUT), help=f"output file (default: {OUT})")
    args = ap.parse_args(argv)
    text = render()
    json.loads(text)  # must be valid JSON
    out = Path(args.out)
    if args.check:
        if not out.exists() or out.read_text() != text:
            print(f"{out}: out of date; run tools/gen_protocol_vectors.py", file=sys.stderr)
            return 1
        print(f"{out}: up to date")
        return 0
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
