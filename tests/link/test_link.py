"""asyncio link against the simulated firmware: over a real pty, over sim://, over socket://,
and through a fake transport that fragments, drops, duplicates, corrupts and delays bytes."""

import asyncio
import math
import os
import random
import socket
import threading
import time

import numpy as np
import pytest

from gimbal_vbac.link import serial_link as L
from gimbal_vbac.link import protocol as P
from gimbal_vbac.config import SerialConfig, ServoConfig
from gimbal_vbac.link.ports import LinkError, Port, open_port
from gimbal_vbac.link.serial_link import SerialLink
from gimbal_vbac.link.units import calibration_from_config, joint_to_offsets_ticks
from gimbal_vbac.sim.target import open_sim_port
from gimbal_vbac.sim.target import PtySimTarget, SimTargetRunner
from gimbal_vbac.sim.firmware import SimulatedFirmware

SERVOS = (ServoConfig(name="yaw"), ServoConfig(name="pitch", zero_offset_deg=90.0),
          ServoConfig(name="roll"))
FULL = 240   # ticks per 20 ms period at the default 12000 ticks/s


def serial_cfg(port: str, **kw) -> SerialConfig:
    base = dict(port=port, handshake_timeout_s=1.0, heartbeat_interval_s=0.05,
                status_interval_s=0.1, reconnect_backoff_min_s=0.05, reconnect_backoff_max_s=0.2)
    base.update(kw)
    return SerialConfig(**base)


async def wait_for(pred, timeout_s: float = 2.0, what: str = "condition"):
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not pred():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"timed out waiting for {what() if callable(what) else what}")
        await asyncio.sleep(0.01)


class RecordingFirmware(SimulatedFirmware):
    """Records the commanded pulses after every servo period, and every target it adopts."""

    def reset(self, *args, **kwargs):
        super().reset(*args, **kwargs)
        self.trace = []
        self.targets_seen = {self.targets_ticks}

    def _period_update(self, start_ms):
        super()._period_update(start_ms)
        self.trace.append((start_ms, self.pulses_ticks, self.enabled))

    def receive(self, data):
        out = super().receive(data)
        self.targets_seen.add(self.targets_ticks)
        return out


class ProtocolFourFirmware(SimulatedFirmware):
    protocol_version = 4


class ProtocolOneFirmware(SimulatedFirmware):
    """A protocol-1 firmware: its HELLO_REPLY has the 36-byte v1 layout (one failsafe time)
    (firmware 0.2.x's v2 layout had 38 bytes; v3 has 48)."""
    protocol_version = 1

    def hello_reply(self):
        v1 = bytes((1, 0, 1, 0, 3, 0, 0xFA, 0x00, 0)) + b"".join(c.pack() for c in self.calibrations)
        return _RawHelloReply(v1)


class _RawHelloReply(P.HelloReply):
    def __init__(self, payload):
        super().__init__()
        object.__setattr__(self, "_raw", payload)

    def to_payload(self):
        return self._raw


def max_period_step(trace) -> int:
    steps = [max(abs(a - b) for a, b in zip(p1, p0))
             for (_, p0, _), (_, p1, _) in zip(trace, trace[1:])]
    return max(steps, default=0)


# ---- conversions ----------------------------------------------------------------------------

def test_joint_to_offsets_per_protocol_section_3():
    # offset = round(2 * (q_deg - zero_offset_deg) * us_per_deg); direction is NOT applied.
    servos = (ServoConfig(us_per_deg=10.0), ServoConfig(zero_offset_deg=90.0, direction=-1),
              ServoConfig(us_per_deg=11.5, zero_offset_deg=-3.0))
    q = np.radians([12.34, 80.0, 2.0])
    assert joint_to_offsets_ticks(q, servos) == (round(2 * 12.34 * 10), -200, round(2 * 5 * 11.5))
    assert joint_to_offsets_ticks(np.radians([1e4, 90, -1e4]), servos) == (32767, 0, -32768)
    with pytest.raises(ValueError, match="expected 3 finite angles"):
        joint_to_offsets_ticks([0.0, math.nan, 0.0], servos)
    with pytest.raises(ValueError, match="expected 3 finite angles"):
        joint_to_offsets_ticks([0.0, 0.0], servos)


def test_joint_rates_to_ticks_per_second():
    servos = (ServoConfig(us_per_deg=10.0), ServoConfig(zero_offset_deg=90.0, direction=-1),
              ServoConfig(us_per_deg=11.5))
    # rate = 2 * rate_deg_s * us_per_deg; no zero offset, no direction (the firmware's).
    assert L.joint_rate_to_ticks_s(np.radians([100.0, -50.0, 2.0]), servos) == (2000, -1000, 46)
    assert L.joint_rate_to_ticks_s(np.radians([1e4, 0, -1e4]), servos) == (32767, 0, -32768)


async def test_setpoint_with_rate_is_extrapolated_by_the_firmware():
    link = SerialLink(serial_cfg("sim://"), SERVOS)
    await link.connect()
    try:
        fw = link.in_process_peer
        await link.enable()
        link.send_joint_targets(np.radians([0.0, 90.0, 0.0]), np.radians([50.0, 0.0, -50.0]))
        # 50 deg/s = 1000 ticks/s: the target runs on for 60 ms at most, i.e. 60 ticks.
        await wait_for(lambda: fw.pulses_ticks == (3060, 3000, 2940), what="extrapolated target")
        await asyncio.sleep(0.1)
        assert fw.pulses_ticks == (3060, 3000, 2940)
    finally:
        await link.close()


def test_calibration_from_config_in_ticks():
    c = calibration_from_config(ServoConfig(min_pulse_us=650.25, max_pulse_us=2350, center_pulse_us=1480,
                                            direction=-1, us_per_deg=10, max_speed_deg_s=600))
    assert c == P.ServoCalibration(1300, 4700, 2960, -1, 12000)
    fast = calibration_from_config(ServoConfig(us_per_deg=100, max_speed_deg_s=5000))
    assert fast.max_speed_ticks_s == 0xFFFF          # saturated to u16


def test_heartbeat_must_beat_the_firmware_timeout():
    with pytest.raises(ValueError, match=r"serial.heartbeat_interval_s \(0.3 s\) must be shorter "
                                         r"than serial.hold_ms \(250 ms\)"):
        SerialLink(serial_cfg("sim://", heartbeat_interval_s=0.3), SERVOS)
    with pytest.raises(ValueError, match=r"serial.release_ms \(200 ms\) must be at least "
                                         r"serial.hold_ms \(250 ms\)"):
        SerialLink(serial_cfg("sim://", release_ms=200), SERVOS)


# ---- opening ports --------------------------------------------------------------------------

def test_refuses_1200_baud():
    with pytest.raises(LinkError) as exc:
        open_port("/dev/ttyACM0", 1200)
    assert "1200 baud" in str(exc.value) and "bootloader" in str(exc.value)
    assert "\n" not in str(exc.value)


async def test_link_refuses_1200_baud_without_touching_the_port(tmp_path):
    link = SerialLink(serial_cfg(str(tmp_path / "never-opened"), baud=1200), SERVOS)
    with pytest.raises(LinkError, match="refusing to open .* at 1200 baud"):
        await link.connect()


def test_open_errors_are_one_line(tmp_path):
    with pytest.raises(LinkError) as exc:
        open_port(str(tmp_path / "nope"), 115200)
    assert str(exc.value) == f"cannot open {tmp_path / 'nope'}: no such device (unplugged? " \
                             f"check the udev symlink)"
    with pytest.raises(LinkError, match="unsupported port URL 'loop://'"):
        open_port("loop://", 115200)
    with pytest.raises(LinkError, match="unsupported sim URL"):
        open_port("sim://x", 115200)


def test_exclusive_open_of_a_pty():
    with PtySimTarget() as target:
        first = open_port(target.path, 115200)
        try:
            with pytest.raises(LinkError, match="in use by another process"):
                open_port(target.path, 115200)
        finally:
            first.close()


# ---- handshake --------------------------------------------------------------------------------

async def test_handshake_timeout_on_silent_pty():
    master, slave = os.openpty()
    path = os.ttyname(slave)
    try:
        link = SerialLink(serial_cfg(path, handshake_timeout_s=0.3), SERVOS)
        t0 = asyncio.get_running_loop().time()
        with pytest.raises(LinkError) as exc:
            await link.connect()
        assert asyncio.get_running_loop().time() - t0 < 1.0
        assert str(exc.value) == (f"no HELLO_REPLY from {path} within 0.3 s — is the gimbal "
                                  f"firmware flashed?")
        assert not link.connected and link.stats().last_error == str(exc.value)
    finally:
        os.close(master)
        os.close(slave)


async def test_handshake_wrong_device_says_what_it_heard():
    master, slave = os.openpty()
    import tty
    tty.setraw(slave)
    path = os.ttyname(slave)
    stop = threading.Event()

    def chatter():                          # a device printing text lines
        while not stop.is_set():
            try:
                os.write(master, b"temperature=21.5\r\n")
            except OSError:
                return
            stop.wait(0.02)
    th = threading.Thread(target=chatter, daemon=True)
    th.start()
    try:
        link = SerialLink(serial_cfg(path, handshake_timeout_s=0.3), SERVOS)
        with pytest.raises(LinkError, match=r"within 0\.3 s — is the gimbal firmware flashed\? "
                                            r"\(received \d+ bytes but no valid frame: wrong device\?\)"):
            await link.connect()
    finally:
        stop.set()
        th.join()
        os.close(master)
        os.close(slave)


class SlowHelloFirmware(SimulatedFirmware):
    """Answers HELLO delay_s late (a board whose USB endpoint blocks, PROTOCOL.md §1), later
    than the host's HELLO retry; served from a thread, so the reply leaves at that time."""

    delay_s = 0.3

    def receive(self, data):
        out = super().receive(data)
        if any(isinstance(f, P.WireFrame) and f.type == P.HelloReply.TYPE
               for f in P.FrameDecoder().feed(out)):
            time.sleep(self.delay_s)
        return out


async def test_a_hello_reply_slower_than_the_retry_still_connects():
    """Each HELLO stays answerable for the whole handshake: with every reply 0.3 s late (the
    retry goes out after 0.25 s) the reply to the first HELLO completes the handshake."""
    assert L.HELLO_RETRY_S < SlowHelloFirmware.delay_s
    target = PtySimTarget(SlowHelloFirmware()).start()
    try:
        link = SerialLink(serial_cfg(target.path, handshake_timeout_s=2.0), SERVOS)
        t0 = time.monotonic()
        hello = await link.connect()
        try:
            assert hello.protocol_version == P.PROTOCOL_VERSION
            assert SlowHelloFirmware.delay_s <= time.monotonic() - t0 < 2.0
            assert link.stats().reply_timeouts >= 1    # a retry went out before the reply
        finally:
            await link.close()
    finally:
        target.close()


@pytest.mark.parametrize("fw_cls, words", [
    (ProtocolFourFirmware, "firmware speaks protocol 4, host speaks 3"),
    (ProtocolOneFirmware, "firmware speaks protocol 1, host speaks 3 (firmware 0.1.0)"),
])
async def test_version_mismatch_names_both_versions(fw_cls, words):
    with PtySimTarget(fw_cls()) as target:
        link = SerialLink(serial_cfg(target.path), SERVOS)
        with pytest.raises(LinkError) as exc:
            await link.connect()
        assert words in str(exc.value)
        assert exc.value.fatal


# ---- over a real pty ----------------------------------------------------------------------------

async def test_pty_link_pushes_failsafe_and_calibration_then_streams():
    servos = (ServoConfig(name="yaw", center_pulse_us=1520.0), SERVOS[1], SERVOS[2])
    with PtySimTarget(RecordingFirmware()) as target:
        fw = target.firmware
        link = SerialLink(serial_cfg(target.path, hold_ms=300, release_ms=1500,
                                     failsafe_action="home"),
                          servos)
        hello = await link.connect()
        try:
            assert hello.protocol_version == 3 and link.stats().fw_version == "0.4.0"
            assert (fw.hold_ms, fw.release_ms, fw.failsafe_action) == \
                (300, 1500, P.FailsafeAction.HOME)
            # Firmware defaults had centre 3000 for servo 0; the config asks 3040.
            (line,) = link.stats().calibration_mismatches
            assert line.startswith("servo 0 (yaw): firmware has min/centre/max 1200/3000/4800")
            assert "config asks min/centre/max 1200/3040/4800" in line
            assert fw.calibrations[0].centre_ticks == 3040
            await link.enable()
            q = np.radians([5.0, 95.0, -2.5])      # offsets +100, +100, -50 ticks
            for _ in range(10):
                assert link.send_joint_targets(q)
                await asyncio.sleep(0.02)
            await wait_for(lambda: fw.pulses_ticks == (3140, 3100, 2950), what="pulses")
            st = await link.get_status()
            assert st.pulses_ticks == (3140, 3100, 2950) and st.enabled
            assert st.dropped == 0 and st.out_of_order == 0 and st.crc_errors == 0
            rtt = await link.ping(b"abc")
            s = link.stats()
            assert 0 < rtt < 0.5 and s.rtt_last_s is not None and s.setpoints_sent >= 10
            assert s.frames_sent > 10 and s.bytes_received > 0 and s.last_status is not None
        finally:
            await link.close()


async def test_nak_is_a_clear_error_and_counted():
    async with PtySimTarget() as target:
        link = SerialLink(serial_cfg(target.path), SERVOS)
        await link.connect()
        try:
            with pytest.raises(LinkError) as exc:
                await link.home()             # disabled
            assert str(exc.value) == ("firmware rejected HOME: wrong state (disabled or "
                                      "failsafe latched)")
            link.send_offsets((100, 0, 0))    # disabled: NAK 4, counted
            await wait_for(lambda: link.stats().naks.get(P.NakCode.STATE, 0) >= 2, what="NAKs")
            assert link.stats().last_nak == (P.SetTargets.TYPE, P.NakCode.STATE)
        finally:
            await link.close()


async def test_reconnect_after_the_port_vanishes(tmp_path):
    path = str(tmp_path / "gimbal-arduino")       # like the udev symlink
    a = PtySimTarget().start()
    os.symlink(a.path, path)
    link = SerialLink(serial_cfg(path, handshake_timeout_s=0.3), SERVOS)
    await link.connect()
    b = None
    try:
        await link.enable()
        a.close()                                  # unplugged: the device and, as udev
        os.unlink(path)                            # does, its symlink go away
        await wait_for(lambda: not link.connected, what="loss detected")
        assert not link.send_joint_targets(np.zeros(3) + np.radians([0, 90, 0]))
        with pytest.raises(LinkError, match="not connected"):
            await link.enable()
        await asyncio.sleep(0.15)                  # a few failed reopen attempts
        b = PtySimTarget().start()                 # plugged back in (a new tty)
        os.symlink(b.path, path)
        await link.wait_connected(3.0)
        s = link.stats()
        assert s.connects == 2 and s.disconnects == 1 and s.setpoints_not_connected == 1, s
        assert (b.firmware.hold_ms, b.firmware.release_ms) == (250, 3000)   # pushed again
        await link.enable()
        link.send_offsets((240, 0, 0))
        await wait_for(lambda: b.firmware.pulses_ticks[0] == 3240,
                       what=lambda: f"motion on new port: enabled={b.firmware.enabled} "
                                    f"failsafe={b.firmware.failsafe} {b.firmware.status()} "
                                    f"{link.stats()}")
    finally:
        await link.close()
        if b is not None:
            b.close()


async def test_reconnect_when_the_firmware_goes_silent(monkeypatch):
    monkeypatch.setattr(L, "RX_SILENCE_MIN_S", 0.2)
    target = PtySimTarget().start()
    try:
        link = SerialLink(serial_cfg(target.path, handshake_timeout_s=0.3), SERVOS)
        await link.connect()
        target.runner.stop()                       # hung firmware, port still there
        await wait_for(lambda: link.stats().disconnects == 1, 2.0, "silence detected")
        assert "no frame from the firmware" in link.stats().last_error
        target.runner._stop.clear()
        target.runner.start_thread()               # the watchdog reset it
        await link.wait_connected(3.0)
        assert link.stats().connects >= 2
    finally:
        await link.close()
        target.close()


# ---- failsafe over sim:// -----------------------------------------------------------------------

class MutablePort(Port):
    """A port whose writes can be blackholed (the host goes silent, the link does not know)."""

    def __init__(self, inner: Port):
        super().__init__(inner.name, inner.fd, inner.close, is_tty=False, peer=inner.peer)
        self.muted = False

    def write(self, data):
        return len(data) if self.muted else super().write(data)


async def test_failsafe_latched_then_cleared_resumes_from_current_pulses_without_jump():
    fw = RecordingFirmware()
    ports = []

    def opener(url, baud):
        ports.append(MutablePort(open_sim_port(fw)))
        return ports[-1]
    link = SerialLink(serial_cfg("sim://", hold_ms=150, heartbeat_interval_s=0.03),
                      SERVOS, opener=opener)
    await link.connect()
    try:
        await link.enable()
        link.send_offsets((1500, -1500, 0), max_step_ticks=20)   # slow: 1 tick/ms
        await asyncio.sleep(0.1)
        ports[0].muted = True                                  # host silence
        await wait_for(lambda: fw.failsafe, 1.0, "failsafe")
        held = fw.pulses_ticks
        assert 3000 < held[0] < 4500                            # stopped mid-way (hold)
        await asyncio.sleep(0.1)
        assert fw.pulses_ticks == held                          # and stays
        ports[0].muted = False
        await wait_for(lambda: link.last_status is not None and link.last_status.failsafe,
                       1.0, "failsafe in STATUS")
        link.send_offsets((0, 0, 0))                            # refused while latched
        await wait_for(lambda: link.stats().naks.get(P.NakCode.STATE, 0) >= 1, 1.0, "NAK 4")
        await asyncio.sleep(0.06)
        assert fw.pulses_ticks == held
        with pytest.raises(LinkError, match="rejected ENABLE: wrong state"):
            await link.enable()
        await link.clear_failsafe()
        assert not fw.failsafe and fw.targets_ticks == fw.pulses_ticks == held
        n0 = len(fw.trace)
        for _ in range(8):
            link.send_offsets((-1000, 1000, 0))
            await asyncio.sleep(0.02)
        await wait_for(lambda: fw.pulses_ticks[:2] == (2000, 4000), 2.0, "new target")
        after = fw.trace[n0:]
        # From the held pulses, one slew-limited step per period: no jump anywhere.
        assert max_period_step(fw.trace) <= FULL
        first_moving = next(p for _, p, _ in after if p != held)
        assert all(abs(a - b) <= FULL for a, b in zip(first_moving, held))
    finally:
        await link.close()


async def test_sim_url_in_process():
    link = SerialLink(serial_cfg("sim://"), SERVOS)
    await link.connect()
    try:
        assert isinstance(link.in_process_peer, SimulatedFirmware)
        await link.enable()
        link.send_joint_targets(np.radians([1.0, 91.0, 0.0]))
        await wait_for(lambda: link.in_process_peer.pulses_ticks == (3020, 3020, 3000))
    finally:
        await link.close()


# ---- latest wins ------------------------------------------------------------------------------

class StuckPort(Port):
    """Accepts nothing until released; records every write."""

    def __init__(self, inner: Port):
        super().__init__(inner.name, inner.fd, inner.close, is_tty=False, peer=inner.peer)
        self.stuck = False
        self.written = bytearray()

    def write(self, data):
        if self.stuck:
            return 0
        n = super().write(data)
        self.written += bytes(data[:n])
        return n


async def test_full_write_buffer_keeps_only_the_latest_setpoint():
    ports = []

    def opener(url, baud):
        ports.append(StuckPort(open_sim_port()))
        return ports[-1]
    link = SerialLink(serial_cfg("sim://", heartbeat_interval_s=5, status_interval_s=5,
                                 hold_ms=60000, release_ms=60000), SERVOS, opener=opener)
    await link.connect()
    try:
        await link.enable()
        port = ports[0]
        port.stuck = True
        port.written.clear()
        for i in range(10):
            assert link.send_offsets((i, 0, 0))
        assert link.stats().setpoints_superseded == 9
        port.stuck = False
        link._conn.flush()
        await asyncio.sleep(0.05)
        frames = [f for f in P.FrameDecoder().feed(bytes(port.written))]
        sets = [P.decode_message(f) for f in frames if f.type == P.SetTargets.TYPE]
        assert sets == [P.SetTargets((9, 0, 0))]
        await wait_for(lambda: port.peer.targets_ticks == (3009, 3000, 3000))
        st = await link.get_status()
        assert st.dropped == 0 and st.out_of_order == 0     # seq assigned at write: no gap
    finally:
        await link.close()


# ---- socket:// ----------------------------------------------------------------------------------

async def test_socket_url():
    srv = socket.create_server(("127.0.0.1", 0))
    port_no = srv.getsockname()[1]
    fw = SimulatedFirmware()
    stop = threading.Event()

    def serve():
        conn, _ = srv.accept()
        with conn:
            SimTargetRunner(conn.fileno(), fw, stop_event=stop).run_blocking()
    th = threading.Thread(target=serve, daemon=True)
    th.start()
    link = SerialLink(serial_cfg(f"socket://127.0.0.1:{port_no}"), SERVOS)
    try:
        await link.connect()
        await link.enable()
        assert fw.enabled
    finally:
        await link.close()
        stop.set()
        th.join(2)
        srv.close()


# ---- a flaky transport, end to end ------------------------------------------------------------

class FlakyPort(Port):
    """Fragments, drops, duplicates, corrupts and delays bytes in both directions (seeded)."""

    def __init__(self, inner: Port, seed: int, p: float):
        super().__init__(inner.name, inner.fd, inner.close, is_tty=False, peer=inner.peer)
        self.rng = random.Random(seed)
        self.p = p
        self.held = b""
        self.damaged = 0                                   # bytes dropped/corrupted/duplicated

    def _mangle(self, data: bytes) -> bytes:
        rng, out = self.rng, bytearray()
        for b in data:
            r = rng.random()
            if r < self.p:
                self.damaged += 1
                continue                                   # dropped
            if r < 2 * self.p:
                self.damaged += 1
                b ^= 1 << rng.randrange(8)                 # corrupted
            out.append(b)
            if rng.random() < self.p:
                self.damaged += 1
                out.append(b)                              # duplicated
        return bytes(out)

    def write(self, data):
        data = bytes(data)
        n = len(data) if len(data) < 3 else self.rng.randrange(1, len(data) + 1)  # fragments
        chunk = self.held + self._mangle(data[:n])
        if self.rng.random() < 0.2:                        # delayed to the next write
            self.held = chunk
            return n
        self.held = b""
        if chunk:
            super().write(chunk)
        return n

    def read(self, n=4096):
        data = super().read(n)
        return data if not data else self._mangle(data)


@pytest.mark.parametrize("seed", [11, 12])
async def test_end_to_end_over_a_flaky_transport(seed):
    fw = RecordingFirmware()
    sent_offsets = set()

    ports = []

    def opener(url, baud):
        ports.append(FlakyPort(open_sim_port(fw), seed, p=0.004))
        return ports[-1]
    link = SerialLink(serial_cfg("sim://", handshake_timeout_s=3.0, hold_ms=1000),
                      SERVOS, opener=opener)
    await link.connect()
    try:
        for attempt in range(5):
            try:
                await link.enable()
                break
            except LinkError:
                continue
        rng = random.Random(seed)
        for i in range(60):
            off = (rng.randrange(-800, 800), rng.randrange(-800, 800), rng.randrange(-800, 800))
            sent_offsets.add(off)
            link.send_offsets(off)
            await asyncio.sleep(0.005)
        final = (123, -321, 77)
        sent_offsets.add(final)
        for _ in range(20):
            link.send_offsets(final)
            await asyncio.sleep(0.01)
        await wait_for(lambda: fw.targets_ticks == (3123, 2679, 3077), 3.0, "final target")
        # Only targets that were sent were ever adopted: no setpoint from a damaged frame.
        allowed = {(3000 + a, 3000 + b, 3000 + c) for a, b, c in sent_offsets} | {(3000,) * 3}
        assert fw.targets_seen <= allowed
        assert max_period_step(fw.trace) <= FULL
        s = link.stats()
        c = fw.counters
        damaged = sum(p.damaged for p in ports)
        assert damaged > 0 and c.crc_errors + c.framing_errors > 0   # damage happened, seen
        # Every error counted on either side comes from a damaged byte (one byte corrupted to
        # 0x00 can split a frame into two bad ones): none made up.
        assert c.crc_errors + c.framing_errors + s.rx_crc_errors + s.rx_framing_errors \
            <= 2 * damaged
        assert s.setpoints_sent > 0
    finally:
        await link.close()


# ---- protocol 3: boot identity, caps, frame period, stamps, silence, exclusivity, cdc-acm ----

async def test_firmware_reset_with_the_port_open_is_seen_and_named(caplog):
    """A watchdog reset behind a port that stays open (a UART, a pty): the next STATUS has
    another boot id; the link names the cause, counts it and starts the session again."""
    import logging
    async with PtySimTarget() as target:
        link = SerialLink(serial_cfg(target.path), SERVOS)
        hello = await link.connect()
        try:
            assert (hello.boot_id, hello.reset_cause) == (0, P.ResetCause.POWER_ON)
            s = link.stats()
            assert (s.boot_id, s.reset_cause, s.firmware_resets) == (0, P.ResetCause.POWER_ON, 0)
            await link.enable()
            with caplog.at_level(logging.WARNING, logger="gimbal_vbac.link.serial_link"):
                with target.runner.lock:
                    target.firmware.reset(P.ResetCause.WATCHDOG)
                await wait_for(lambda: link.stats().connects == 2, 3.0, "re-handshake")
            s = link.stats()
            assert (s.boot_id, s.reset_cause, s.firmware_resets) == (1, P.ResetCause.WATCHDOG, 1)
            assert s.reset_cause_name.startswith("watchdog") and s.disconnects == 1
            assert any("link lost: firmware reset (watchdog" in r.getMessage()
                       for r in caplog.records)
            assert any("the firmware was reset (watchdog" in r.getMessage()
                       and "boot id 0x0000 -> 0x0001" in r.getMessage() for r in caplog.records)
            # the new session is usable: HELLO was sent again (motion needs it, NAK 5 else)
            await link.enable()
            assert target.firmware.enabled and target.firmware.version_ok
        finally:
            await link.close()


async def test_reset_between_connections_is_counted_at_the_handshake():
    fw = SimulatedFirmware()
    with PtySimTarget(fw) as target:
        link = SerialLink(serial_cfg(target.path), SERVOS)
        await link.connect()
        await link.close()
        with target.runner.lock:
            fw.reset(P.ResetCause.POWER_ON, warm=False)          # power cycle: id 0x100
        await link.connect()
        try:
            s = link.stats()
            assert (s.boot_id, s.firmware_resets, s.reset_cause) == (0x100, 1, P.ResetCause.POWER_ON)
        finally:
            await link.close()


async def test_calibration_outside_the_firmware_caps_is_a_fatal_config_error():
    fw = SimulatedFirmware(caps=P.Caps(1000, 4800, 12000))     # a firmware built with 2400 us
    servos = (ServoConfig(name="yaw", max_pulse_us=2450), SERVOS[1], SERVOS[2])
    with PtySimTarget(fw) as target:
        link = SerialLink(serial_cfg(target.path), servos)
        with pytest.raises(LinkError) as exc:
            await link.connect()
    msg = str(exc.value)
    assert exc.value.fatal and msg.startswith("servos[0] (yaw): max 2450 us above the firmware's "
                                              "cap 2400 us (GIMBAL_MAX_PULSE_US)")
    assert "\n" not in msg and fw.calibrations[0] == P.DEFAULT_CALIBRATION   # nothing sent


@pytest.mark.parametrize("hz, period", [(50, 20), (333, 3), (100, 10), (334, 3)])
async def test_servos_frame_hz_is_pushed_at_connect(hz, period):
    async with PtySimTarget() as target:
        link = SerialLink(serial_cfg(target.path, servos_frame_hz=hz), SERVOS)
        await link.connect()
        try:
            assert target.firmware.period_ms == period
            st = await link.get_status()
            assert st.period_ms == period and link.stats().frame_period_ms == period
            # the period computed before the change keeps its 20 ms
            assert 1 <= st.next_period_ms <= max(period, 20)
        finally:
            await link.close()
    assert L.frame_period_ms(333.0) == 3 and L.frame_period_ms(50) == 20


async def test_status_replies_carry_the_stamp_of_their_request():
    async with PtySimTarget() as target:
        link = SerialLink(serial_cfg(target.path, status_interval_s=0.05), SERVOS)
        await link.connect()
        try:
            await wait_for(lambda: link.stats().last_status is not None and
                           link.stats().last_status_t_sent is not None, what="a stamped STATUS")
            s = link.stats()
            assert s.last_status.stamp != 0
            assert s.last_status_t_sent <= s.last_status_t_mono < s.last_status_t_sent + 0.5
            assert s.last_status.stamp == int(s.last_status_t_sent * 1e6) & 0xFFFFFFFF
        finally:
            await link.close()


async def test_a_peer_sending_only_garbage_is_not_a_live_firmware():
    """The silence check counts valid frames, not bytes."""
    with PtySimTarget() as target:
        link = SerialLink(serial_cfg(target.path), SERVOS)
        await link.connect()
        target.runner.stop()                     # the firmware is gone; noise stays
        stop = threading.Event()

        def noise():
            while not stop.is_set():
                try:
                    os.write(target.master_fd, b"\x55\x66\x77\x00")
                except OSError:
                    return
                stop.wait(0.02)
        th = threading.Thread(target=noise, daemon=True)
        th.start()
        try:
            await wait_for(lambda: link.stats().disconnects >= 1, 3.0, "silence detected")
            assert "no frame from the firmware" in link.stats().last_error
            assert link.stats().rx_framing_errors + link.stats().rx_crc_errors > 10
        finally:
            stop.set()
            th.join(1.0)
            await link.close()


def test_port_is_exclusive_a_second_open_gets_ebusy(tmp_path):
    """TIOCEXCL: pyserial's flock alone lets a plain open() through. (CAP_SYS_ADMIN bypasses
    TIOCEXCL, so as root the second opener runs as nobody.)"""
    import errno
    import tty
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)

    def second_open() -> int:
        """errno of open() in a child process (0: it opened), unprivileged if we are root."""
        if os.geteuid() == 0:
            os.chmod(path, 0o666)
        pid = os.fork()
        if pid == 0:                                    # child: no exec, only these calls
            code = 0
            try:
                if os.geteuid() == 0:
                    os.setgid(65534)
                    os.setuid(65534)
                os.close(os.open(path, os.O_RDWR | os.O_NOCTTY))
            except OSError as e:
                code = e.errno or 1
            os._exit(code)
        return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])
    try:
        port = open_port(path)
        try:
            assert second_open() == errno.EBUSY
        finally:
            port.close()
        assert second_open() == 0                       # released with the port
    finally:
        os.close(slave)
        os.close(master)


class _QueuePort(Port):
    """A socketpair port whose TIOCOUTQ is what the test says (cdc-acm reports URBs x 1280)."""

    def __init__(self, sock, driver, outq):
        super().__init__("fake", sock.fileno(), sock.close, is_tty=False, driver=driver)
        self.outq = outq

    def out_waiting(self) -> int:
        return self.outq


def test_backlog_is_judged_the_way_the_driver_reports_it():
    a, b = socket.socketpair()
    try:
        acm = _QueuePort(a, "cdc_acm", 1280)
        assert not acm.backlogged()            # one URB in flight: the device is taking it
        acm.outq = 2560
        assert acm.backlogged()                # a second one queued behind it
        pty = _QueuePort(b, None, 64)
        assert not pty.backlogged()
        pty.outq = 65
        assert pty.backlogged()
    finally:
        a.close()
        b.close()


async def test_setpoints_are_not_held_back_by_one_cdc_acm_urb_in_flight():
    """What cdc-acm reports while a frame is on its way (1280) no longer holds every setpoint
    to the 5 ms poll; two URBs in flight still do (latest wins)."""
    fw = SimulatedFirmware()
    ours, theirs = socket.socketpair()
    runner = SimTargetRunner(theirs.fileno(), fw).start_thread()
    port = _QueuePort(ours, "cdc_acm", 1280)
    link = SerialLink(serial_cfg("fake"), SERVOS, opener=lambda url, baud: port)
    try:
        await link.connect()
        await link.enable()
        sent = link.stats().setpoints_sent
        for k in range(5):
            link.send_offsets((k, 0, 0))       # no await: each one goes out at once
        assert link.stats().setpoints_sent == sent + 5
        port.outq = 2 * 1280
        for k in range(5):
            link.send_offsets((k, 1, 0))
        s = link.stats()
        assert s.setpoints_sent == sent + 5 and s.setpoints_superseded == 4
    finally:
        await link.close()
        runner.stop()
        theirs.close()


# ---- re-arming where the servos are: PRESET_PULSES (firmware 0.4.0) ---------------------------

async def test_reset_with_the_port_open_then_preset_and_enable_never_passes_the_centre():
    """The servos stand at a pose away from the centres; the firmware resets behind an open
    pty (disabled, commanded pulses back at the centres: an ENABLE now would output them).
    After the link's reconnect, preset(the host's last angles) + enable(): every pulse the
    pins show from the first one on is the preset pose, and the next setpoint is approached
    one slew step per period from it, never through the centres."""
    with PtySimTarget(RecordingFirmware()) as target:
        fw = target.firmware
        link = SerialLink(serial_cfg(target.path), SERVOS)
        await link.connect()
        try:
            await link.enable()
            q = np.radians([20.0, 75.0, -10.0])            # offsets +400, -300, -200 ticks
            pose = (3400, 2700, 2800)
            for _ in range(12):
                link.send_joint_targets(q)
                await asyncio.sleep(0.02)
            await wait_for(lambda: fw.pulses_ticks == pose, what="the pose")
            with target.runner.lock:
                fw.reset(P.ResetCause.WATCHDOG)            # the trace restarts too
            await wait_for(lambda: link.stats().connects == 2 and link.connected, 3.0,
                           "the reconnect after the reset")
            with target.runner.lock:
                assert fw.pulses_ticks == (3000, 3000, 3000) and not fw.enabled
            await link.preset(q)
            with target.runner.lock:
                assert fw.pulses_ticks == fw.targets_ticks == pose and not fw.enabled
            await link.enable()
            await asyncio.sleep(0.1)                       # ~5 periods: nothing moves
            with target.runner.lock:
                on = [p for _, p, en in fw.trace if en]
            assert len(on) >= 3 and all(p == pose for p in on), on
            q2 = np.radians([35.0, 60.0, -25.0])           # further out: +700, -600, -500
            far = (3700, 2400, 2500)
            for _ in range(15):
                link.send_joint_targets(q2)
                await asyncio.sleep(0.02)
            await wait_for(lambda: fw.pulses_ticks == far, what="the next setpoint")
            with target.runner.lock:
                on = [p for _, p, en in fw.trace if en]
            assert on[0] == pose
            assert max_period_step([(0, p, True) for p in on]) <= FULL
            for ch in range(3):                            # one side of the centre throughout
                side = pose[ch] > 3000
                assert all((p[ch] > 3000) == side and p[ch] != 3000 for p in on), (ch, on)
            assert link.stats().firmware_resets == 1
        finally:
            await link.close()


async def test_preset_errors_are_one_line():
    async with PtySimTarget() as target:
        link = SerialLink(serial_cfg(target.path), SERVOS)
        with pytest.raises(LinkError, match="not connected to"):
            await link.preset(np.zeros(3))
        await link.connect()
        try:
            with pytest.raises(ValueError, match="expected 3 finite angles"):
                await link.preset([0.0, math.nan, 0.0])
            await link.enable()
            with pytest.raises(LinkError) as exc:
                await link.preset(np.radians([0.0, 90.0, 0.0]))
            assert str(exc.value) == ("firmware rejected PRESET_PULSES: wrong state (enabled, "
                                      "or failsafe latched: only while disabled, after "
                                      "CLEAR_FAILSAFE)")
            assert not exc.value.fatal and link.stats().last_nak == (P.PresetPulses.TYPE, 4)
            await link.disable()
            await link.preset(np.radians([1e4, 90.0, -1e4]))   # saturated, then clamped
            st = await link.get_status()
            assert st.pulses_ticks == (4800, 3000, 1200) and st.at_limit == (True, False, True)
        finally:
            await link.close()


class FirmwareZeroThree(SimulatedFirmware):
    """Firmware 0.3.0: protocol 3 without PRESET_PULSES (it answers NAK 1, unknown type)."""

    fw_version = (0, 3, 0)
    _HANDLERS = {k: v for k, v in SimulatedFirmware._HANDLERS.items() if k is not P.PresetPulses}


async def test_preset_on_firmware_0_3_0_says_to_flash_and_is_fatal(caplog):
    import logging
    with PtySimTarget(FirmwareZeroThree()) as target:
        link = SerialLink(serial_cfg(target.path), SERVOS)
        with caplog.at_level(logging.WARNING, logger="gimbal_vbac.link.serial_link"):
            await link.connect()                       # same protocol: the handshake passes
        try:
            assert any("firmware 0.3.0 has no PRESET_PULSES" in r.getMessage()
                       for r in caplog.records)
            with pytest.raises(LinkError) as exc:
                await link.preset(np.radians([0.0, 90.0, 0.0]))
            assert str(exc.value) == (f"firmware rejected PRESET_PULSES: unknown type (firmware "
                                      f"0.3.0 on {target.path} predates it: flash firmware "
                                      f"0.4.0 or later from firmware/arduino)")
            assert exc.value.fatal
            await link.enable()                        # everything else still works
        finally:
            await link.close()
