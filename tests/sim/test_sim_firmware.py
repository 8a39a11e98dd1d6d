"""Simulated firmware against the shared vectors -- and the vectors against the spec.

The vectors are generated from SimulatedFirmware, so replaying them alone would prove only
that the code agrees with itself. The tests below also decode the expected replies and check
them against values computed here, independently, from PROTOCOL.md: the slew law
(step = max(1, max_speed * period_ms // 1000) per period), the timing (the pulse of the
period starting at S = 20k is computed at S - 1: a setpoint received before then is in it),
the failsafe timing, the counters, the flags, the boot identity and the EEPROM slots.
"""

import importlib.util
import json
import os
import random
import select
import sys
import time
from pathlib import Path

import pytest
try:
    from hypothesis import given, settings
    from hypothesis import strategies as st
except ImportError:                    # pragma: no cover - the seeded loop below still runs
    given = None

from gimbal_vbac.link import protocol as P
from gimbal_vbac.sim.firmware import (EEPROM_BOOT_ADDR, EEPROM_SIZE, EEPROM_SLOTS, PERIOD_MS,
                                      SimulatedFirmware, encode_eeprom_record)
from gimbal_vbac.sim.target import PtySimTarget, SimTargetRunner

REPO = Path(__file__).resolve().parents[2]
VECTOR_FILE = REPO / "tests" / "vectors" / "protocol_vectors.json"
VECTORS = json.loads(VECTOR_FILE.read_text())
SCRIPTS = {s["name"]: s for s in VECTORS["scripts"]}


def load_generator():
    spec = importlib.util.spec_from_file_location("gen_protocol_vectors",
                                                  REPO / "tools" / "gen_protocol_vectors.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def decode_all(hexstr: str) -> list[tuple[int, P.Message | tuple]]:
    dec = P.FrameDecoder()
    out = []
    for item in dec.feed(bytes.fromhex(hexstr)):
        if isinstance(item, P.WireFrame):
            try:
                out.append((item.seq, P.decode_message(item)))
            except P.WireError:
                out.append((item.seq, ("raw", item.type, item.payload)))
    return out


def replies(name: str) -> list[tuple[int, list]]:
    """(t_ms, decoded replies) per step of a script; resets appear as (None, [])."""
    return [(None, []) if s.get("reset") else (s["t_ms"], [m for _, m in decode_all(s["expect"])])
            for s in SCRIPTS[name]["steps"]]


def statuses(name: str) -> list[tuple[int, P.Status]]:
    return [(t, m) for t, ms in replies(name) for m in ms if isinstance(m, P.Status)]


def naks(name: str) -> list[tuple[int, int]]:
    return [(m.rejected_type, m.code) for _, ms in replies(name) for m in ms
            if isinstance(m, P.Nak)]


def slew(start: int, target: int, periods: int, step: int) -> int:
    """Independent slew law: move by at most `step` per period."""
    d = target - start
    return target if abs(d) <= periods * step else start + (periods * step if d > 0 else -periods * step)


def updates_between(t0: int, t1: int, period: int = PERIOD_MS) -> int:
    """Period updates u = kP - 1 with t0 < u <= t1: those that see a setpoint received at t0
    (bytes at u itself come after the update at u) and that a STATUS at t1 reflects."""
    return (t1 + 1) // period - (t0 + 1) // period


FULL = 12000 * 20 // 1000     # 240 ticks per period at the default 12000 ticks/s


# ---- the vectors file -----------------------------------------------------------------------

def test_vectors_file_format():
    assert VECTORS["protocol_version"] == P.PROTOCOL_VERSION == 3
    assert set(VECTORS) == {"protocol_version", "crc", "cobs", "frames", "scripts"}
    for sc in VECTORS["scripts"]:
        assert set(sc) == {"name", "eeprom", "steps"}
        assert sc["eeprom"] == "erased" or len(bytes.fromhex(sc["eeprom"])) <= EEPROM_SIZE
        t = 0
        for stp in sc["steps"]:
            if stp.get("reset"):
                assert set(stp) == {"reset", "cause", "warm"} and stp["reset"] is True
                assert stp["cause"] in P.ResetCause.NAMES and isinstance(stp["warm"], bool)
                t = 0
                continue
            assert set(stp) == {"t_ms", "host", "expect"}
            assert isinstance(stp["t_ms"], int) and stp["t_ms"] >= t
            t = stp["t_ms"]
            bytes.fromhex(stp["host"]), bytes.fromhex(stp["expect"])
    for f in VECTORS["frames"]:
        assert set(f) == {"name", "type", "seq", "payload", "wire"}


def test_vectors_regenerate_identically():
    gen = load_generator()
    assert gen.render() == VECTOR_FILE.read_text(), \
        "tests/vectors/protocol_vectors.json is stale: run tools/gen_protocol_vectors.py"


@pytest.mark.parametrize("name", list(SCRIPTS))
def test_simulated_firmware_replays_script(name):
    sc = SCRIPTS[name]
    fw = SimulatedFirmware(None if sc["eeprom"] == "erased" else bytes.fromhex(sc["eeprom"]))
    for i, stp in enumerate(sc["steps"]):
        if stp.get("reset"):
            fw.reset(stp["cause"], stp["warm"])
            continue
        fw.advance_to(stp["t_ms"])
        got = fw.receive(bytes.fromhex(stp["host"]))
        assert got.hex() == stp["expect"], f"{name} step {i} (t={stp['t_ms']} ms)"


def test_simulated_firmware_replays_byte_by_byte():
    """Fragmented delivery gives the same replies (receive() is a stream)."""
    for name, sc in SCRIPTS.items():
        fw = SimulatedFirmware(None if sc["eeprom"] == "erased" else bytes.fromhex(sc["eeprom"]))
        for stp in sc["steps"]:
            if stp.get("reset"):
                fw.reset(stp["cause"], stp["warm"])
                continue
            fw.advance_to(stp["t_ms"])
            got = b"".join(fw.receive(bytes((b,))) for b in bytes.fromhex(stp["host"]))
            assert got.hex() == stp["expect"], name


def test_generic_invariants_of_all_scripts():
    """Replies answer requests in order with the request's seq; NAKs name the request type;
    uptime equals the step time; STATUS echoes the stamp and names the next period start
    within one period; pulses stay inside the mechanical caps."""
    def messages(dec, hexstr):
        out = []
        for item in dec.feed(bytes.fromhex(hexstr)):
            if isinstance(item, P.WireFrame):
                try:
                    out.append((item.seq, P.decode_message(item)))
                except P.WireError:
                    out.append((item.seq, ("raw", item.type, item.payload)))
        return out

    for name, sc in SCRIPTS.items():
        host_dec = P.FrameDecoder()       # a frame may span steps
        for stp in sc["steps"]:
            if stp.get("reset"):
                host_dec = P.FrameDecoder()
                continue
            reqs = messages(host_dec, stp["host"])
            reps = decode_all(stp["expect"])
            req_seqs = [s for s, _ in reqs]
            rep_seqs = [s for s, _ in reps]
            it = iter(req_seqs)
            assert all(s in it for s in rep_seqs), f"{name}: replies out of request order"
            by_seq = {s: m for s, m in reqs}
            for seq, m in reps:
                req = by_seq[seq]
                rtype = req.TYPE if isinstance(req, P.Message) else req[1]
                if isinstance(m, P.Nak):
                    assert m.rejected_type == rtype
                elif isinstance(m, P.Ack):
                    assert m.acked_type == rtype
                elif isinstance(m, P.Status):
                    assert rtype == P.GetStatus.TYPE and m.uptime_ms == stp["t_ms"]
                    assert m.stamp == (req.stamp or 0) and m.uptime_frac_ticks == 0
                    assert 1 <= m.next_period_ms <= m.period_ms and m.late_periods == 0
                    assert all(1000 <= p <= 5000 for p in m.pulses_ticks)
                elif isinstance(m, P.HelloReply):
                    assert rtype == P.Hello.TYPE and m.protocol_version == 3
                    assert m.fw_version == (0, 4, 0) and m.servo_count == 3
                    assert m.caps == P.Caps(1000, 5000, 16000)
                elif isinstance(m, P.Pong):
                    assert rtype == P.Ping.TYPE and m.data == req.data
            # Every request but SET_TARGETS gets exactly one reply; SET_TARGETS none or a NAK.
            for seq, req in reqs:
                n = rep_seqs.count(seq)
                if isinstance(req, P.SetTargets):
                    assert n <= 1
                elif len(set(req_seqs)) == len(req_seqs):
                    assert n == 1, f"{name}: {req} got {n} replies"


def test_vector_coverage():
    """The scripts exercise every NAK code but EEPROM failure, every message type, every reset
    cause, warm and cold boots."""
    codes = {c for name in SCRIPTS for _, c in naks(name)}
    assert codes == {1, 2, 3, 4, 5, 7}
    resets = {(stp["cause"], stp["warm"]) for sc in VECTORS["scripts"] for stp in sc["steps"]
              if stp.get("reset")}
    assert {c for c, _ in resets} == set(P.ResetCause.NAMES) and {w for _, w in resets} == {True, False}
    sent = {m.TYPE for sc in VECTORS["scripts"] for stp in sc["steps"] if not stp.get("reset")
            for _, m in decode_all(stp["host"]) if isinstance(m, P.Message)}
    assert {t for t in P._MESSAGES if t < 0x80} <= sent


# ---- the vectors, checked against the spec by hand-computed values ----------------------------

def test_vector_handshake_defaults():
    (t0, (hr,)), *_ = replies("handshake")
    assert hr.flags == 0 and (hr.hold_ms, hr.release_ms) == (250, 3000) and hr.action == P.FailsafeAction.HOLD
    assert hr.calibrations == (P.ServoCalibration(1200, 4800, 3000, 1, 12000),) * 3
    assert [s.pulses_ticks for _, s in statuses("handshake")] == [(3000, 3000, 3000)] * 2
    assert isinstance(replies("handshake")[2][1][0], P.Pong)   # lone 0x00s ignored


def test_vector_version_mismatch():
    r = replies("hello_version_mismatch")
    assert r[0][1][0].protocol_version == 3                   # the firmware's own version
    assert naks("hello_version_mismatch")[:4] == [(2, 5), (3, 5), (5, 5), (2, 5)]
    assert isinstance(r[7][1][0], P.Ack)                      # ENABLE after a good HELLO
    assert naks("hello_version_mismatch")[-1] == (1, 2)       # empty HELLO
    assert statuses("hello_version_mismatch")[-1][1].enabled


def test_vector_slew_law():
    st_ = dict(statuses("enable_set_targets_slew"))
    # SET_TARGETS at t=1: (+1000, -1000, +100) from 3000.
    for t in (18, 19, 20, 45, 100):
        n = updates_between(1, t)
        assert st_[t].pulses_ticks == (slew(3000, 4000, n, FULL), slew(3000, 2000, n, FULL),
                                       slew(3000, 3100, n, FULL)), t
    assert st_[18].pulses_ticks == (3000, 3000, 3000)          # the update of 20 runs at 19
    assert st_[19].pulses_ticks == st_[20].pulses_ticks == (3240, 2760, 3100)
    # New target at t=101 (-500, 0, 0): from (4000, 2000, 3100).
    for t in (160, 230):
        n = updates_between(101, t)
        assert st_[t].pulses_ticks == (slew(4000, 2500, n, FULL), slew(2000, 3000, n, FULL),
                                       slew(3100, 3000, n, FULL))


def test_vector_disable_keeps_pulse_and_enable_does_not_move():
    st_ = dict(statuses("enable_disable_keeps_pulse"))
    two = 2 * FULL
    assert st_[100].pulses_ticks == (3000 + two, 3000 + two, 3000 - two) and not st_[100].enabled
    assert st_[150].pulses_ticks == st_[100].pulses_ticks and st_[150].enabled
    n = updates_between(151, 180)
    assert n == 2
    assert st_[180].pulses_ticks == (slew(3480, 3000, n, FULL),) * 2 + (slew(2520, 3000, n, FULL),)


def test_vector_max_step():
    st_ = dict(statuses("max_step"))
    assert st_[60].pulses_ticks == (3150, 2850, 3150)         # 3 x 50
    assert st_[80].pulses_ticks == (3150 + FULL, 2850 - FULL, 3150 + FULL)
    assert st_[100].pulses_ticks == (3390 + FULL, 2610 - FULL, 3390 + FULL)
    assert st_[120].pulses_ticks == (3630 - FULL, 2370 + FULL, 3630 - FULL)   # 1000 > 240
    assert st_[140].pulses_ticks == (3390 - 7, 2610 + 7, 3390 - 7)
    assert st_[160].pulses_ticks == (3383 - FULL, 2617 + FULL, 3383 - FULL)  # HOME: full speed


def trunc_div(a: int, b: int) -> int:
    """C integer division (towards zero), independently of the module's."""
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b > 0) else -q


def test_vector_rate_extrapolation():
    st_ = dict(statuses("set_targets_rate_extrapolation"))
    # SET_TARGETS at t_rx = 5: offsets (0, 0, 100), rates (1000, -1001, 500); servo 2 has
    # direction -1. Target for the pulse starting at t: offset + trunc(rate * min(t - 5, 60) / 1000).
    def target(t):
        dt = min(t - 5, 60)
        o = [off + trunc_div(r * dt, 1000) for off, r in zip((0, 0, 100), (1000, -1001, 500))]
        return (3000 + o[0], 3000 + o[1], 3000 - o[2])
    assert st_[6].pulses_ticks == (3000, 3000, 3000)
    for t in (20, 40, 60, 80, 100):
        assert st_[t].pulses_ticks == target(t // 20 * 20), t   # steps << 240: pulse = target
    assert st_[20].pulses_ticks == (3015, 2985, 2893)           # trunc(-15.015) = -15
    assert st_[100].pulses_ticks == (3060, 2940, 2870)          # capped at 60 ms
    # In range at receipt (4790), clamped by the extrapolation at the 120 period (4809).
    assert st_[102].at_limit == (False, False, False)
    assert st_[121].at_limit == (True, False, False) and st_[121].pulses_ticks[0] == 3060 + FULL
    # With max_step 10 the pulse moves 10 per period whatever the rate.
    assert st_[160].pulses_ticks[:2] == (3300 - 20, 3000 + 20)
    # The stale SET_TARGETS (a rate of 32767) was ignored; HOME ended the extrapolation.
    assert st_[240].pulses_ticks == (3000, 3000, 3000) and st_[240].out_of_order == 1


def test_vector_rate_stops_at_failsafe():
    st_ = dict(statuses("rate_stops_at_failsafe_and_bad_lengths"))
    # t_rx = 1, hold_ms 50: the 60 check latches before that update; periods 20 and 40 ran.
    held = tuple(3000 + trunc_div(r * 39, 1000) for r in (-3000, 3000, 1000))
    assert st_[100].pulses_ticks == held and st_[100].failsafe
    assert st_[200].pulses_ticks == held
    assert naks("rate_stops_at_failsafe_and_bad_lengths") == [(2, 2)] * 4


def test_vector_clamp_and_at_limit():
    st_ = dict(statuses("clamp_at_limit_direction"))
    # servo 0: 3000 + 2000 -> 4800 (limit); servo 1: 3000 - 32768 -> 1200 (limit);
    # servo 2 has direction -1: 3000 - 500 = 2500 (in range).
    assert st_[2].at_limit == (True, True, False) and st_[2].pulses_ticks == (3000,) * 3
    assert st_[200].pulses_ticks == (4800, 1200, 2500)
    assert st_[202].at_limit == (True, False, True)           # 32767 and -(-32768) both clamp
    assert st_[204].at_limit == (False, False, False)


def test_vector_sequence_counters():
    st_ = dict(statuses("sequence_dropped_out_of_order"))
    assert (st_[7].dropped, st_[7].out_of_order) == (2, 3)    # seq 3,4 lost; 4, 5, 3 stale
    assert st_[40].pulses_ticks[0] == 3300                    # stale -900 was never applied
    assert st_[41].dropped == 2 + 127                         # d = 128
    assert st_[42].out_of_order == 4                          # d = 129
    assert st_[43].dropped == 129 + 119                       # 135 -> 255
    assert st_[44].dropped == 248 and st_[44].out_of_order == 4   # 255 -> 0 wraps in order
    assert st_[46].dropped == 248 and st_[46].out_of_order == 4   # HELLO 77 restarts tracking
    pong = [m for _, ms in replies("sequence_dropped_out_of_order") for m in ms
            if isinstance(m, P.Pong)]
    assert pong == [P.Pong(b"\x03")]                          # stale non-setpoints still run
    assert all(s.dropped == s.out_of_order == 0
               for _, s in statuses("sequence_first_frame_after_reset"))


def test_vector_crc_and_framing_errors():
    st_ = dict(statuses("crc_and_framing_errors_resync"))
    assert (st_[3].crc_errors, st_[3].framing_errors) == (2, 0)
    assert st_[6].framing_errors == 3          # short body, bad COBS, overlong
    assert st_[9].framing_errors == 4          # overflow across steps counted once
    assert st_[11].framing_errors == 5         # junk glued to a frame
    assert st_[16].framing_errors == 6         # 45-byte body
    assert st_[60].pulses_ticks == (3000, 3000, 3000)   # corrupt SET_TARGETS never applied
    r = dict(replies("crc_and_framing_errors_resync"))
    assert r[1] == [] and r[2] == [] and r[12] == [] and r[13] == [P.Pong(b"frag")]
    assert r[14] == [P.Nak(P.Ping.TYPE, P.NakCode.LENGTH)]    # 44-byte body is a frame


def test_vector_failsafe_hold():
    st_ = dict(statuses("failsafe_hold_latched_then_clear"))
    # SET_TARGETS at t=10 with max_step 50; last valid frame t=10, timeout 250: the first
    # failsafe check with 250 ms of silence is the period update at 279 (at 259 it is 249),
    # which latches before its pulse update, so the updates at 19..259 moved: 13.
    latch = next(u for u in range(19, 400, 20) if u - 10 >= 250)
    assert latch == 279
    n = updates_between(10, latch - 1)
    assert n == 13
    held = (3000 + 50 * n, 3000 - 50 * n, 3000 + 50 * n)
    assert st_[300].pulses_ticks == held and st_[300].failsafe and st_[300].enabled
    assert naks("failsafe_hold_latched_then_clear") == [(2, 4), (3, 4), (5, 4), (3, 4)]
    assert st_[305].failsafe and not st_[305].enabled         # latched across DISABLE
    assert not st_[307].failsafe
    # After CLEAR + ENABLE + SET_TARGETS(0) at t=309: from the held pulses, no jump.
    for t in (325, 345):
        k = updates_between(309, t)
        assert st_[t].pulses_ticks == tuple(slew(p, 3000, k, FULL) for p in held)


def test_vector_failsafe_boundary():
    st_ = dict(statuses("failsafe_boundary"))
    assert not st_[1000].failsafe and not st_[1249].failsafe and not st_[1498].failsafe
    assert st_[1748].failsafe                                  # 1748 - 1498 == 250
    assert st_[1748].enabled and not st_[1748].failsafe_action_applied   # stage 1: holding
    assert not st_[1800].failsafe


def test_vector_failsafe_two_stages():
    st_ = dict(statuses("failsafe_two_stage_release"))
    # hold_ms 100, release_ms 300, action release; last frame (PING) at 60.
    held = (3200, 3000, 2800)
    assert st_[200].failsafe and st_[200].enabled and not st_[200].failsafe_action_applied
    assert st_[200].pulses_ticks == held
    # GET_STATUS at 200 is a valid frame: the silence restarts, stage 2 waits for 300 ms more.
    assert st_[499].enabled and not st_[499].failsafe_action_applied    # 299 ms: not yet
    assert st_[799].failsafe_action_applied and not st_[799].enabled   # exactly 300 ms
    assert st_[799].failsafe and st_[799].pulses_ticks == held         # released, not moved
    assert st_[800].flags == 0                                          # cleared, still disabled
    st_ = dict(statuses("failsafe_two_stage_home"))
    # hold_ms 100, release_ms 200, action home; last frame at 1: holds from the check at 119
    # (the servos reached (4000, 2000) at the update at 99), homes at quarter speed from the
    # check at 219, whose update is the first home step.
    quarter = FULL // 4
    k = updates_between(200, 290)
    assert k == 4
    assert st_[290].pulses_ticks == (4000 - k * quarter, 2000 + k * quarter, 3000) == \
        (3760, 2240, 3000)
    assert st_[290].failsafe and st_[290].failsafe_action_applied and st_[290].enabled
    assert st_[340].pulses_ticks == st_[290].pulses_ticks and st_[340].flags == P.STATUS_ENABLED


def test_vector_failsafe_home_quarter_speed():
    st_ = dict(statuses("failsafe_home_quarter_speed"))
    quarter = FULL // 4
    # Last valid frame (PING) at 90, hold_ms = release_ms = 100: latched and homing at the
    # check at 199 (silence 109); that update is the first home step. Pulses were at
    # (4000, 2000) since the update at 99.
    for t in (250, 400):
        k = updates_between(180, t)
        assert st_[t].pulses_ticks == (slew(4000, 3000, k, quarter), slew(2000, 3000, k, quarter),
                                       3000)
        assert st_[t].failsafe
    assert st_[450].pulses_ticks == st_[400].pulses_ticks and not st_[450].failsafe
    assert st_[481].pulses_ticks == tuple(slew(p, 3000, updates_between(451, 481), FULL)
                                          for p in st_[450].pulses_ticks)


def test_vector_failsafe_release():
    st_ = dict(statuses("failsafe_release"))
    assert st_[100].failsafe and not st_[100].enabled
    assert st_[100].pulses_ticks == (3200, 3000, 2800)
    assert naks("failsafe_release") == [(2, 4), (2, 4)]        # latched, then disabled
    assert st_[125].pulses_ticks == (3000, 3000, 3000) and st_[125].enabled


def test_vector_calibration_validation():
    # servo 3; min below / max above the caps (NAK 7); centre == min, centre == max,
    # min > centre, direction 0 and 2, speed 0; two bad lengths; then SET_FAILSAFE: hold < 20,
    # release > 60000, action 3, release < hold; 4-byte payload
    assert naks("set_calibration_validation") == [(6, 3), (6, 7), (6, 7)] + [(6, 3)] * 6 + \
        [(6, 2)] * 2 + [(11, 3)] * 4 + [(11, 2)]
    hellos = [m for _, ms in replies("set_calibration_validation") for m in ms
              if isinstance(m, P.HelloReply)]
    assert hellos[1].calibrations[0] == P.ServoCalibration(1000, 5000, 2999, 1, 1)
    assert hellos[1].calibrations[2] == P.ServoCalibration(3200, 4000, 3500, -1, 12000)
    (t, s), = statuses("set_calibration_validation")
    assert s.pulses_ticks == (3000, 3000, 3000)                # disabled: no move, no jump
    assert (hellos[2].hold_ms, hellos[2].release_ms, hellos[2].action) == \
        (60000, 60000, P.FailsafeAction.HOME)
    st2 = dict(statuses("set_calibration_reclamps_while_enabled"))
    # only the target is clamped: the pulse slews into the new range (60 ticks per period)
    assert st2[102].pulses_ticks[1] == 4000 and st2[102].at_limit == (False, True, False)
    assert st2[125].pulses_ticks[1] == 3940
    assert st2[185].pulses_ticks[1] == 3800
    assert st2[245].pulses_ticks[1] == 3800 - 3 * (1000 * 20 // 1000)
    st3 = dict(statuses("set_calibration_disabled_then_enable_slews_in"))
    assert st3[100].pulses_ticks[0] == 2000 and not st3[100].enabled
    assert st3[102].pulses_ticks[0] == 2000 and st3[102].enabled   # ENABLE: no jump to 2400
    assert st3[125].pulses_ticks[0] == 2060
    assert st3[245].pulses_ticks[0] == 2400


def test_vector_save_calibration_survives_reset():
    r = replies("save_calibration_then_reset")
    hellos = [m for _, ms in r for m in ms if isinstance(m, P.HelloReply)]
    assert [(h.boot_id, h.reset_cause) for h in hellos] == \
        [(0, P.ResetCause.POWER_ON), (1, P.ResetCause.WATCHDOG), (0x100, P.ResetCause.POWER_ON)]
    for hr in hellos[1:]:
        assert hr.calibration_from_eeprom and hr.flags == P.HELLO_CAL_EEPROM
        assert hr.calibrations[1] == P.ServoCalibration(1000, 5000, 2900, -1, 6000)
        assert (hr.hold_ms, hr.release_ms, hr.action) == (500, 4000, P.FailsafeAction.HOME)
    st_ = statuses("save_calibration_then_reset")
    assert st_[0][1].calibration_from_eeprom                   # set by SAVE
    assert st_[1][1].pulses_ticks == (3100, 2800, 3100)        # direction -1 on servo 1
    assert st_[2][1].pulses_ticks == (3000, 2900, 3000) and not st_[2][1].enabled
    assert st_[2][1].uptime_ms == 5 and st_[2][1].boot_id == 1
    assert st_[3][1].boot_id == 0x100 and st_[3][1].reset_cause == P.ResetCause.POWER_ON


def hellos_of(name: str) -> list[P.HelloReply]:
    return [m for _, ms in replies(name) for m in ms if isinstance(m, P.HelloReply)]


def test_vector_eeprom_images():
    hr, after = hellos_of("eeprom_valid_record")
    assert hr.calibration_from_eeprom and (hr.hold_ms, hr.release_ms, hr.action) == (1000, 2000, 2)
    assert hr.calibrations[2] == P.ServoCalibration(1000, 5000, 2000, -1, 400)
    assert hr.period_ms == 10 and statuses("eeprom_valid_record")[0][1].period_ms == 10
    assert (after.hold_ms, after.period_ms) == (250, 10)      # the save went to slot B
    for name in ("eeprom_bad_crc_defaults", "eeprom_invalid_values_defaults",
                 "eeprom_bad_magic_defaults", "eeprom_invalid_failsafe_defaults",
                 "eeprom_v1_record_defaults", "eeprom_v2_record_defaults",
                 "eeprom_record_outside_caps_defaults", "eeprom_record_bad_period_defaults"):
        hr = replies(name)[0][1][0]
        assert not hr.calibration_from_eeprom, name
        assert hr.calibrations == (P.ServoCalibration(),) * 3
        assert (hr.hold_ms, hr.release_ms, hr.action, hr.period_ms) == (250, 3000, 0, 20)


def test_vector_eeprom_slots_a_and_b():
    """Slots A (0) and B (64): the valid one with the newer seq (mod 2^16) loads; a save goes
    to the other slot; a torn save leaves the previous record in force."""
    first, after = hellos_of("eeprom_ab_newer_slot_b")
    assert (first.hold_ms, first.action, first.period_ms) == (400, P.FailsafeAction.HOME, 5)
    assert first.calibrations == (P.ServoCalibration(1300, 4700, 3000, -1, 5000),) * 3
    assert after.hold_ms == 500 and after.period_ms == 5      # the save (A, seq 7) won
    (wrap,) = hellos_of("eeprom_ab_sequence_wraps")
    assert wrap.hold_ms == 400                                # seq 0 (B) after 0xFFFF (A)
    before, after = hellos_of("eeprom_ab_interrupted_save_keeps_previous")
    assert before.hold_ms == after.hold_ms == 300 and before.calibration_from_eeprom
    (_, last) = hellos_of("eeprom_ab_saves_alternate")
    assert last.hold_ms == 600 and last.calibrations[0] == P.ServoCalibration(1300, 4700, 3000, 1, 9000)
    # the same saves by hand: A, B, A with seq 1, 2, 3
    fw = SimulatedFirmware()
    for k in range(3):
        fw.receive(P.encode_frame(P.SetFailsafe(300 + k, 3000, 0), 2 * k) +
                   P.encode_frame(P.SaveCalibration(), 2 * k + 1))
        addr = EEPROM_SLOTS[k % 2]
        assert bytes(fw.eeprom[addr:addr + 40]) == \
            encode_eeprom_record((P.ServoCalibration(),) * 3, 300 + k, 3000, 0, 20, seq=k + 1)
    # a torn write of the next save (into B) leaves A (seq 3) in force after the reset
    fw.eeprom[EEPROM_SLOTS[1] + 10] ^= 0xFF
    fw.reset()
    assert fw.hold_ms == 302 and fw.calibration_from_eeprom


def test_eeprom_record_layout_literal():
    rec = encode_eeprom_record((P.ServoCalibration(),) * 3, 250, 3000, 0, 20, seq=1)
    assert len(rec) == 40
    assert rec[:5].hex(" ") == "56 47 03 01 00"              # magic, version 3, seq 1
    assert rec[5:14].hex(" ") == "b0 04 c0 12 b8 0b 01 e0 2e"
    assert rec[32:38].hex(" ") == "fa 00 b8 0b 00 14"        # failsafe, period 20
    assert int.from_bytes(rec[38:], "little") == P.crc16_ccitt_false(rec[:38])
    fw = SimulatedFirmware()
    fw.receive(P.encode_frame(P.SaveCalibration(), 0))
    assert bytes(fw.eeprom[:40]) == rec
    # the rest stays erased, but for the cold-boot counter (erased 0xFF + 1 at power-on)
    rest = bytes(fw.eeprom[40:])
    assert rest[EEPROM_BOOT_ADDR - 40] == 0x00
    assert rest[:EEPROM_BOOT_ADDR - 40] + rest[EEPROM_BOOT_ADDR - 39:] == \
        b"\xff" * (EEPROM_SIZE - 41)


def test_vector_unknown_and_length_naks():
    assert naks("unknown_type_nak") == [(0x00, 1), (0x0E, 1), (0x7F, 1), (0x80, 1), (0x88, 1),
                                        (0xFF, 1)]
    assert naks("bad_length_nak") == [(3, 2), (4, 2), (5, 2), (8, 2), (7, 2), (10, 2),
                                      (2, 2), (2, 2), (2, 2), (11, 2), (2, 2)]
    assert naks("ping_pong") == [(9, 2)]
    assert naks("state_nak_and_home") == [(2, 4), (5, 4)]
    st_ = dict(statuses("state_nak_and_home"))
    assert st_[60].pulses_ticks == (3600, 2400, 3300)
    assert st_[100].pulses_ticks == tuple(slew(p, 3000, 2, FULL) for p in (3600, 2400, 3300))


def test_vector_mechanical_caps():
    # speed 16001 and 65535 above the 16000 ticks/s cap (7), speed 0 (3), the v2 range (7),
    # servo 3 (3, before the caps), min > centre (3, before the caps); at the caps: ACK
    assert naks("mechanical_caps_nak") == [(6, 7), (6, 7), (6, 3), (6, 7), (6, 3), (6, 3)]
    ((t, st_),) = statuses("mechanical_caps_nak")
    assert st_.pulses_ticks == (1200, 3000, 5000)             # servo 2 stops at the cap
    assert st_.at_limit == (True, False, True)


def test_vector_version_gate_after_reset():
    assert naks("version_gate_needs_hello") == [(3, 5), (5, 5), (2, 5), (3, 5)]
    (t, st_), = [x for x in statuses("version_gate_needs_hello") if x[1].enabled]
    assert st_.boot_id == 1 and st_.reset_cause == P.ResetCause.WATCHDOG


def test_vector_boot_identity():
    got = [(h.boot_id, h.reset_cause) for h in hellos_of("boot_identity")]
    R = P.ResetCause
    # low byte: warm resets since the last cold boot; high byte: cold boots (EEPROM byte 128)
    assert got == [(0x0000, R.POWER_ON), (0x0001, R.EXTERNAL), (0x0002, R.WATCHDOG),
                   (0x0100, R.POWER_ON), (0x0101, R.BOOTLOADER), (0x0102, R.UPLOAD),
                   (0x0103, R.UNKNOWN), (0x0200, R.BROWN_OUT)]
    assert [(s.boot_id, s.reset_cause) for _, s in statuses("boot_identity")] == \
        [got[0], got[1], got[3]]
    assert [h.boot_id for h in hellos_of("boot_identity_cold_counter_wraps")] == [0xFF00, 0x0000]


def test_vector_lead_next_pulse():
    """A setpoint received before S - 1 is in the pulse starting at S; one at S - 1 is not."""
    st_ = dict(statuses("lead_next_pulse"))
    assert st_[19].pulses_ticks[0] == 3100 and st_[19].next_period_ms == 1   # SET at 18
    assert st_[39].pulses_ticks[0] == 3100 and st_[39].next_period_ms == 1   # SET at 39: late
    assert st_[40].next_period_ms == 20 and st_[40].next_period_start_ms == 60
    assert st_[59].pulses_ticks[0] == 2900


def test_vector_frame_period():
    assert naks("frame_period") == [(12, 3), (12, 3), (12, 2), (12, 2)]
    st_ = dict(statuses("frame_period"))
    step3 = 12000 * 3 // 1000                                 # 36 ticks per 3 ms period
    # the 3 ms period applies from the pulse starting at 20 (computed at 19); updates then at
    # 19, 22, 25, ...; the STATUS at 50 reflects 19..49
    assert st_[18].pulses_ticks[0] == 3000 and st_[18].period_ms == 3
    n = lambda t: (t - 19) // 3 + 1                          # noqa: E731
    for t in (19, 25, 50):
        assert st_[t].pulses_ticks[:2] == (3000 + step3 * n(t), 3000 - step3 * n(t)), t
    assert (st_[19].next_period_ms, st_[25].next_period_ms, st_[50].next_period_ms) == (1, 1, 3)
    # 20 ms again from the pulse of 53 on (that update, at 52, already steps 240 ticks)
    assert st_[52].pulses_ticks[0] == 3000 + step3 * n(50) + FULL and st_[52].period_ms == 20
    assert st_[80].pulses_ticks[0] == st_[52].pulses_ticks[0] + FULL   # update at 72
    assert st_[80].next_period_start_ms == 93
    (h,) = hellos_of("frame_period")[-1:]
    assert h.period_ms == 20 and h.calibration_from_eeprom


def test_vector_status_stamp():
    got = [s.stamp for _, s in statuses("get_status_stamp_echo")]
    assert got == [0xDEADBEEF, 0, 0, 0x12345678]
    assert naks("get_status_stamp_echo") == [(8, 2)] * 3


def acks(name: str) -> list[int]:
    return [m.acked_type for _, ms in replies(name) for m in ms if isinstance(m, P.Ack)]


PRESET = P.PresetPulses.TYPE


def test_vector_preset_while_disabled_then_enable():
    """PRESET_PULSES while disabled sets pulses = targets = centre + offset at once; the
    disabled period updates leave them; ENABLE starts there and moves nothing; a setpoint
    sent with the ENABLE is approached one slew step per period from the preset pulses."""
    st_ = dict(statuses("preset_while_disabled_then_enable"))
    assert acks("preset_while_disabled_then_enable") == [PRESET, 3, 4, PRESET, 3]
    preset = (3000 + 400, 3000 - 300, 3000 + 100)
    assert st_[1].pulses_ticks == st_[50].pulses_ticks == preset and not st_[50].enabled
    assert st_[100].pulses_ticks == preset and st_[100].enabled   # 3 enabled updates: no move
    second = (3000 - 1000, 3000 + 1000, 3000)
    assert st_[104].pulses_ticks == second                       # no update since 103
    for t in (120, 200):
        k = updates_between(103, t)
        assert st_[t].pulses_ticks == tuple(slew(p, 3000, k, FULL) for p in second), t
    assert st_[120].pulses_ticks == (2000 + FULL, 4000 - FULL, 3000)


def test_vector_preset_refused_while_enabled_or_latched():
    name = "preset_refused_while_enabled_or_latched"
    # no HELLO: 5 (version before length and state); enabled: 4; lengths 5 and 7: 2;
    # latched (although disabled): 4
    assert naks(name) == [(PRESET, 5), (PRESET, 4), (PRESET, 2), (PRESET, 2), (PRESET, 4)]
    st_ = dict(statuses(name))
    assert st_[40].pulses_ticks == (slew(3000, 3500, updates_between(1, 40), FULL), 3000, 3000)
    # silence from t=40: the first check with 250 ms of it is the update at 299
    assert next(u for u in range(19, 400, 20) if u - 40 >= 250) == 299
    assert st_[320].failsafe and st_[320].pulses_ticks == (3500, 3000, 3000)
    # after CLEAR_FAILSAFE (disabled, not latched) the preset is taken
    assert acks(name) == [P.Enable.TYPE, P.Disable.TYPE, P.ClearFailsafe.TYPE, PRESET]
    assert st_[325].pulses_ticks == (3000, 3000, 3000) and not st_[325].enabled
    assert not st_[325].failsafe


def test_vector_preset_out_of_range_clamped():
    """Clamped into each servo's calibration range (servo 1: 1000..5000 centre 2500; servo 2:
    1300..4700, direction -1), at-limit flags as SET_TARGETS sets them; ENABLE clears them."""
    st_ = dict(statuses("preset_out_of_range_clamped"))
    want = (min(3000 + 32767, 4800), max(2500 - 32768, 1000), 3000 - (-1500))
    assert want == (4800, 1000, 4500)
    assert st_[2].pulses_ticks == want and st_[2].at_limit == (True, True, False)
    assert st_[4].pulses_ticks == st_[60].pulses_ticks == want and st_[4].enabled
    assert st_[4].at_limit == (False, False, False)


def test_vector_preset_after_reset():
    """A watchdog reset with the port open: the firmware is back at its centres, disabled; a
    preset of the host's last setpoint, then ENABLE: the pulses never go to the centres, and
    the next setpoint starts one slew step from the preset."""
    sts = statuses("preset_after_reset")
    before = sts[0][1]
    assert before.pulses_ticks == (4000, 2400, 3200) and before.boot_id == 0
    after_reset, preset, enabled, moving = (s for _, s in sts[1:])
    assert (after_reset.boot_id, after_reset.reset_cause) == (1, P.ResetCause.WATCHDOG)
    assert after_reset.pulses_ticks == (3000, 3000, 3000) and not after_reset.enabled
    assert preset.pulses_ticks == enabled.pulses_ticks == before.pulses_ticks
    assert enabled.enabled and not preset.enabled
    assert moving.pulses_ticks == (4000 - FULL, 2400 + FULL, 3000)   # 3200 -> 3000 in one step


# ---- SimulatedFirmware API ------------------------------------------------------------------

def test_clock_is_monotonic_and_reset_restarts_it():
    fw = SimulatedFirmware()
    fw.advance_to(100)
    with pytest.raises(ValueError, match="clock cannot go back: now 100 ms, asked 99 ms"):
        fw.advance_to(99)
    fw.reset()
    assert fw.now_ms == 0 and not fw.enabled and fw.pulses_ticks == (3000, 3000, 3000)


def test_counters_saturate_at_u16():
    fw = SimulatedFirmware()
    fw.receive(b"\x01\x00" * 65540)          # 65540 empty-body frames: framing errors
    assert fw.counters.framing_errors == 0xFFFF
    (f,) = P.FrameDecoder().feed(fw.receive(P.encode_frame(P.GetStatus(), 0)))
    assert P.decode_message(f).framing_errors == 0xFFFF


def test_pulses_us_and_properties():
    fw = SimulatedFirmware()
    fw.receive(P.encode_frame(P.Hello(), 0) + P.encode_frame(P.Enable(), 1) +
               P.encode_frame(P.SetTargets((1, -1, 2)), 2))
    fw.advance_to(19)                     # the pulse of the period starting at 20
    assert fw.pulses_ticks == (3001, 2999, 3002)
    assert fw.pulses_us == (1500.5, 1499.5, 1501.0)
    assert fw.targets_ticks == (3001, 2999, 3002)
    assert fw.enabled and not fw.failsafe and fw.version_ok


def test_eeprom_image_too_big():
    with pytest.raises(ValueError, match="EEPROM image of 1025 bytes, expected at most 1024"):
        SimulatedFirmware(b"\x00" * 1025)


def check_garbage_applies_nothing(chunks, seed) -> None:
    """Random bytes around a corrupted real setpoint frame never move a target."""
    fw = SimulatedFirmware()
    fw.receive(P.encode_frame(P.Hello(), 0) + P.encode_frame(P.Enable(), 1))
    before = fw.targets_ticks
    rng = random.Random(seed)
    good = P.encode_frame(P.SetTargets((500, 500, 500)), 2)
    for c in chunks:
        bad = bytearray(good)
        k = rng.randrange(len(bad) - 1)
        bit = rng.randrange(8)
        if bad[k] == 1 << bit:            # keep it COBS (no 0x00 inside): flip another bit
            bit = (bit + 1) % 8
        bad[k] ^= 1 << bit
        fw.receive(c + b"\x00" + bytes(bad))
        assert fw.targets_ticks == before, \
            f"setpoint applied from corrupt input {c.hex()} {bytes(bad).hex()}"


def test_garbage_never_applies_a_setpoint_seeded():
    rng = random.Random(77)
    for i in range(200):
        chunks = [bytes(rng.randrange(256) for _ in range(rng.randrange(60)))
                  for _ in range(rng.randrange(10))]
        check_garbage_applies_nothing(chunks, i)


if given is not None:
    @settings(max_examples=150, deadline=None)
    @given(st.lists(st.binary(max_size=60), max_size=10), st.integers(0, 2**32 - 1))
    def test_garbage_never_applies_a_setpoint(chunks, seed):
        check_garbage_applies_nothing(chunks, seed)


# ---- real-time runners ----------------------------------------------------------------------

def _exchange(fd: int, data: bytes, want: int, timeout_s: float = 2.0) -> list[P.Message]:
    os.write(fd, data)
    dec = P.FrameDecoder()
    got: list[P.Message] = []
    deadline = time.monotonic() + timeout_s
    while len(got) < want and time.monotonic() < deadline:
        r, _, _ = select.select([fd], [], [], 0.05)
        if r:
            got += [P.decode_message(f) for f in dec.feed(os.read(fd, 4096))
                    if isinstance(f, P.WireFrame)]
    return got


def test_pty_target_thread_answers_and_failsafes_on_wall_clock():
    with PtySimTarget() as target:
        fd = os.open(target.path, os.O_RDWR | os.O_NOCTTY)
        try:
            (hr,) = _exchange(fd, P.encode_frame(P.Hello(P.PROTOCOL_VERSION), 0), 1)
            assert isinstance(hr, P.HelloReply)
            msgs = _exchange(fd, P.encode_frame(P.SetFailsafe(40, 40, 0), 1)
                             + P.encode_frame(P.Enable(), 2), 2)
            assert msgs == [P.Ack(0x0B), P.Ack(0x03)]
            time.sleep(0.12)                  # silence > 40 ms: the runner latches on its own
            assert target.firmware.failsafe
            (st_,) = _exchange(fd, P.encode_frame(P.GetStatus(), 3), 1)
            assert st_.failsafe and st_.uptime_ms >= 100
        finally:
            os.close(fd)


async def test_pty_target_asyncio_driver():
    import asyncio
    async with PtySimTarget() as target:
        fd = os.open(target.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            os.write(fd, P.encode_frame(P.Ping(b"as"), 0))
            dec, got = P.FrameDecoder(), []
            for _ in range(100):
                await asyncio.sleep(0.01)
                try:
                    got += dec.feed(os.read(fd, 100))
                except BlockingIOError:
                    continue
                if got:
                    break
            assert P.decode_message(got[0]) == P.Pong(b"as")
        finally:
            os.close(fd)


def test_runner_on_socketpair_stops_at_eof():
    import socket
    a, b = socket.socketpair()
    runner = SimTargetRunner(a.fileno()).start_thread()
    try:
        (pong,) = _exchange(b.fileno(), P.encode_frame(P.Ping(b"x"), 0), 1)
        assert pong == P.Pong(b"x")
        b.close()
        runner._thread.join(2.0)
        assert runner.peer_closed
    finally:
        runner.stop()
        a.close()


def test_sim_target_cli_prints_pty_path_and_serves(tmp_path):
    import subprocess
    link = tmp_path / "gimbal"
    eeprom = tmp_path / "eeprom.bin"
    proc = subprocess.Popen([sys.executable, "-m", "gimbal_vbac.sim.target", "--link", str(link),
                             "--eeprom", str(eeprom)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path == str(link) and os.path.islink(link)
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        try:
            msgs = _exchange(fd, P.encode_frame(P.SaveCalibration(), 0), 1, timeout_s=5)
            assert msgs == [P.Ack(P.SaveCalibration.TYPE)]
        finally:
            os.close(fd)
    finally:
        proc.terminate()
        proc.wait(5)
    assert proc.returncode == 0, proc.stderr.read()
    assert not os.path.exists(link)
    assert eeprom.read_bytes()[:3] == b"\x56\x47\x03"       # SAVE persisted to the image file


def test_sim_target_cli_bad_flags_one_line():
    import subprocess
    r = subprocess.run([sys.executable, "-m", "gimbal_vbac.sim.target", "--socket", "nope"],
                       capture_output=True, text=True, timeout=20)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "gimbal-vbac sim-target: --socket: expected HOST:PORT (e.g. 127.0.0.1:5760), got 'nope'"]
