"""Servo firmware tests: the C core against the shared vectors, the AVR build, and the real
firmware in simavr behind a pty (firmware-in-the-loop).

Needs gcc/g++ (host tests), gcc-avr + avr-libc + binutils-avr + arduino-core-avr (AVR build),
libsimavr-dev + libelf-dev (FIL). With CI=true a missing tool fails the test; locally it is
skipped with the reason. Build outputs go to firmware/arduino/build/.
"""

from __future__ import annotations

import asyncio
import importlib.util
import json
import math
import os
import random
import re
import select
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from gimbal_vbac.link import protocol as P
from gimbal_vbac.sim.firmware import SimulatedFirmware

ROOT = Path(__file__).resolve().parents[2]
FW = ROOT / "firmware" / "arduino"
BUILD = FW / "build"
SKETCH = FW / "gimbal_servo"        # the Arduino IDE sketch folder: the firmware's sources
VECTORS = ROOT / "tests" / "vectors" / "protocol_vectors.json"
ARDUINO_CORE = Path("/usr/share/arduino/hardware/arduino/avr/cores/arduino/Arduino.h")

APT_HINT = ("apt-get install -y --no-install-recommends gcc-avr avr-libc binutils-avr "
            "arduino-core-avr libsimavr-dev libelf-dev pkg-config")

# ATmega32U4: 32 KiB flash of which the Caterina bootloader keeps 4 KiB (boards.txt
# micro.upload.maximum_size = 28672), 2.5 KiB RAM. Issue 4 budget: flash <= 60 %, RAM <= 50 %.
FLASH_BYTES = 28672
RAM_BYTES = 2560
FLASH_BUDGET = 0.60
RAM_BUDGET = 0.50

CYCLES_PER_TICK = 8          # 16 MHz CPU cycles per 0.5 us Timer1 tick
CYCLES_PER_US = 16
DEFAULT_STEP_TICKS = 240     # 12000 ticks/s * 20 ms: the default slew step per period


def _require(what: str, missing: list[str]) -> None:
    if not missing:
        return
    msg = f"{what} needs {', '.join(missing)} ({APT_HINT})"
    if os.environ.get("CI") == "true":
        pytest.fail(msg)
    pytest.skip(msg)


def _missing_host() -> list[str]:
    return [t for t in ("make", "gcc", "g++") if shutil.which(t) is None]


def _missing_avr() -> list[str]:
    out = [t for t in ("make", "avr-gcc", "avr-g++", "avr-gcc-ar", "avr-objcopy", "avr-size")
           if shutil.which(t) is None]
    if not Path("/usr/lib/avr/include/avr/io.h").exists():
        out.append("avr-libc")
    if not ARDUINO_CORE.exists():
        out.append("arduino-core-avr")
    return out


def _missing_sim() -> list[str]:
    out = _missing_avr() + [t for t in ("gcc",) if shutil.which(t) is None]
    if not Path("/usr/include/simavr/sim_avr.h").exists() or \
            not Path("/usr/include/simavr/parts/uart_pty.h").exists():
        out.append("libsimavr-dev")
    if not Path("/usr/include/libelf.h").exists() and not Path("/usr/include/gelf.h").exists():
        out.append("libelf-dev")
    return out


def _make(*targets: str) -> str:
    jobs = str(os.cpu_count() or 2)
    r = subprocess.run(["make", "-C", str(FW), "-j", jobs, *targets], capture_output=True,
                       text=True, timeout=300)
    if r.returncode != 0:
        pytest.fail(f"make {' '.join(targets)} failed (exit {r.returncode}):\n"
                    f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    return r.stdout


# ---- (1) the C core replays the shared vectors ------------------------------------------------

def _load(name: str, path: Path):
    """A standard-library helper module of firmware/arduino (also used without pytest)."""
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod               # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


# the JSON vectors in host_vectors.c's line format, as `make test` converts them
vectors_to_lines = _load("gimbal_fw_vectors_to_lines",
                         FW / "test" / "vectors_to_lines.py").vectors_to_lines
scripted = _load("gimbal_fw_scripted", FW / "sim" / "scripted.py")


@pytest.fixture(scope="module")
def host_vectors_bin() -> Path:
    _require("the host build of the firmware core", _missing_host())
    _make("host-test")
    return BUILD / "host_vectors"


def test_core_replays_shared_vectors(host_vectors_bin: Path, tmp_path: Path):
    vectors = json.loads(VECTORS.read_text())
    assert vectors["protocol_version"] == P.PROTOCOL_VERSION
    header = (SKETCH / "fw_core.h").read_text()
    assert re.search(rf"#define FW_PROTOCOL_VERSION {P.PROTOCOL_VERSION}u", header)
    lines = tmp_path / "vectors.txt"
    lines.write_text(vectors_to_lines(vectors))
    r = subprocess.run([str(host_vectors_bin), str(lines)], capture_output=True, text=True,
                       timeout=60)
    n = len(vectors["crc"]) + len(vectors["cobs"]) + len(vectors["frames"]) + \
        len(vectors["scripts"])
    summary = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else ""
    assert r.returncode == 0 and summary == f"{n} passed, 0 failed", \
        f"C core vs shared vectors:\n{r.stdout[-6000:]}\n{r.stderr[-3000:]}"


def test_vector_replayer_reports_a_mismatch(host_vectors_bin: Path, tmp_path: Path):
    """The replayer is not a rubber stamp: a corrupted expectation fails, with the bytes shown."""
    vectors = json.loads(VECTORS.read_text())
    script = next(s for s in vectors["scripts"] if s["name"] == "handshake")
    step = next(st for st in script["steps"] if st.get("expect"))
    step["expect"] = step["expect"][:-4] + ("00" if step["expect"][-4:-2] != "00" else "11") + "00"
    lines = tmp_path / "bad.txt"
    lines.write_text(vectors_to_lines({"crc": [], "cobs": [], "frames": [], "scripts": [script]}))
    r = subprocess.run([str(host_vectors_bin), str(lines)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1
    assert "0 passed, 1 failed" in r.stdout and "expected" in r.stdout and "got" in r.stdout


def test_core_survives_corrupt_input(host_vectors_bin: Path):
    """Bounded fuzz loop under ASan/UBSan (test/fuzz_core.c): no crash, no hang, and nothing
    rejected by an independent decoder (framing, length, CRC) ever changes a setpoint."""
    for seed in (1, 2):
        r = subprocess.run([str(BUILD / "fuzz_core"), "30000", str(seed)], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0 and r.stdout.rstrip().endswith(": ok"), \
            f"fuzz seed {seed}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"


# ---- (2) the AVR build fits ------------------------------------------------------------------

def _avr_size(elf: Path) -> tuple[int, int]:
    """(flash, static RAM) bytes: flash = .text + .data, RAM = .data + .bss + .noinit."""
    out = subprocess.run(["avr-size", "-A", str(elf)], capture_output=True, text=True,
                         check=True).stdout
    sec = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            sec[parts[0]] = int(parts[1])
    flash = sec.get(".text", 0) + sec.get(".data", 0)
    ram = sec.get(".data", 0) + sec.get(".bss", 0) + sec.get(".noinit", 0)
    return flash, ram


@pytest.fixture(scope="module")
def avr_builds() -> dict[str, Path]:
    _require("the AVR firmware build", _missing_avr())
    _make("all", "uart")
    return {"usb": BUILD / "gimbal_fw.elf", "uart": BUILD / "gimbal_fw_uart.elf"}


def test_sketch_folder_opens_in_the_arduino_ide():
    """firmware/arduino/gimbal_servo/ is an Arduino IDE sketch: the .ino is named after the
    folder, and the folder holds exactly the sources the Makefile builds (the IDE compiles
    every .ino/.c/.cpp in it; test and simulator code with their own main() stay outside)."""
    ino = SKETCH / "gimbal_servo.ino"
    assert ino.is_file()
    sources = {p.name for p in SKETCH.iterdir() if p.suffix in (".ino", ".c", ".cpp", ".h")}
    assert sources == {"gimbal_servo.ino", "gimbal_fw.cpp", "fw_core.c", "fw_core.h"}
    assert "int main(" not in (SKETCH / "fw_core.c").read_text()
    main = (SKETCH / "gimbal_fw.cpp").read_text()
    assert "void setup(void)" in main and "void loop(void)" in main   # the IDE's entry points
    assert "#include <Arduino.h>" not in (SKETCH / "fw_core.h").read_text()
    makefile = (FW / "Makefile").read_text()
    assert "SKETCH := gimbal_servo" in makefile and "$(SKETCH)/$(SKETCH).ino" in makefile


def test_avr_build_fits_atmega32u4(avr_builds: dict[str, Path], capsys):
    assert (BUILD / "gimbal_fw.hex").stat().st_size > 0
    for variant, elf in avr_builds.items():
        info = subprocess.run(["avr-readelf", "-h", str(elf)], capture_output=True, text=True)
        assert "Atmel AVR" in info.stdout or info.returncode != 0   # readelf may be absent
        flash, ram = _avr_size(elf)
        with capsys.disabled():
            print(f"\n[firmware {variant}] atmega32u4: flash {flash} B "
                  f"({100 * flash / FLASH_BYTES:.1f} % of {FLASH_BYTES}), static RAM {ram} B "
                  f"({100 * ram / RAM_BYTES:.1f} % of {RAM_BYTES})")
        assert flash <= FLASH_BUDGET * FLASH_BYTES, f"{variant}: flash {flash} B over budget"
        assert ram <= RAM_BUDGET * RAM_BYTES, f"{variant}: RAM {ram} B over budget"
    # the USB build really is the Arduino core's CDC stack, the UART build is not
    syms = subprocess.run(["avr-nm", str(avr_builds["usb"])], capture_output=True,
                          text=True).stdout
    assert "Serial" in syms and "USB" in syms


# ---- (3) firmware-in-the-loop in simavr ------------------------------------------------------

@dataclass
class PulseEvent:
    ch: int
    width_cycles: int | None      # None: the output stopped ("off")
    t_ms: float
    last_rise_ms: float | None = None   # "off": when the last pulse started (simulated ms)


# Wall-clock bound on one answer of the harness's clock: beyond it simavr is stuck, not slow.
HARNESS_STUCK_S = 30.0


class Harness:
    """build/harness running the UART firmware; collects the pin measurements it prints.

    The tests wait on the firmware's (simulated) clock, never on the wall clock: on a loaded
    machine simavr runs slower than real time (in CI it was seen at a fifth of it), and a
    wait of 0.5 s on the wall clock is then 0.1 s for the firmware. The harness never runs
    faster than real time to catch up, so a host silence is never longer for the firmware
    than the host made it. GIMBAL_FIL_SPEED (default 1) caps simavr at that fraction of real
    time: `GIMBAL_FIL_SPEED=0.1 pytest tests/firmware` runs these tests as the slowest machine
    would."""

    def __init__(self, elf: Path, *args: str):
        speed = os.environ.get("GIMBAL_FIL_SPEED", "1")
        self.proc = subprocess.Popen([str(BUILD / "harness"), "-s", speed, *args, str(elf)],
                                     stdout=subprocess.PIPE, stdin=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.pty = None
        self.events: list[PulseEvent] = []
        self.lines: list[str] = []
        self._lock = threading.Lock()
        self._clock = threading.Condition(self._lock)
        self._now_ms: float | None = None
        self._now_count = 0
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            self.lines.append(line.rstrip())
            if line.startswith("pty "):
                self.pty = line.split()[1]
                break
        if self.pty is None:
            self.stop()
            pytest.fail("simavr harness printed no pty:\n" + "\n".join(self.lines))
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def timer1_ms(self) -> float:
        """Simulated time (ms) Timer1 started: the firmware clock's zero (the first boot)."""
        with self._lock:
            return next(float(x.split()[1]) for x in self.lines if x.startswith("timer1 "))

    def resets(self) -> list[float]:
        """Simulated times (ms) of resets after start-up (watchdog)."""
        with self._lock:
            return [float(x.split()[1]) for x in self.lines if x.startswith("reset ")]

    def _read(self) -> None:
        for line in self.proc.stdout:
            line = line.rstrip()
            with self._lock:
                self.lines.append(line)
                f = line.split()
                if f[:1] == ["now"]:
                    self._now_ms = float(f[1])
                    self._now_count += 1
                    self._clock.notify_all()
                elif f[:1] == ["pulse"] and len(f) >= 4:
                    if f[2] == "off":
                        self.events.append(PulseEvent(int(f[1]), None, float(f[3]),
                                                      float(f[4])))
                    else:
                        self.events.append(PulseEvent(int(f[1]), int(f[2]), float(f[4])))

    def sim_ms(self) -> float:
        """The simulated time now (ms), asked of the harness: when this returns, every line
        the harness printed before it (pulses, resets, rx0) has been read."""
        with self._clock:
            count = self._now_count
        self.command("now")
        with self._clock:
            if not self._clock.wait_for(lambda: self._now_count > count, HARNESS_STUCK_S) \
                    and self._now_count == count:
                raise AssertionError(f"simavr harness stuck: no clock answer in "
                                     f"{HARNESS_STUCK_S} s:\n" + "\n".join(self.lines[-20:]))
            return self._now_ms

    def wait_sim(self, ms: float) -> None:
        """Let ms of the firmware's time pass (at least)."""
        t_end = self.sim_ms() + ms
        while (left := t_end - self.sim_ms()) > 0:
            # simavr runs at most at real time: sleeping what is left never overshoots much
            time.sleep(max(0.002, left / 1000.0))

    def wait_for(self, ready, within_ms: float, what: str):
        """Poll ready() until it is true (returns its value), failing with `what` when ms of
        the firmware's time pass first."""
        t_end = self.sim_ms() + within_ms
        while True:
            now = self.sim_ms()             # before ready(): the lines up to now are in
            got = ready()
            if got:
                return got
            if now >= t_end:
                raise AssertionError(f"{what} (within {within_ms:.0f} ms of firmware time)")
            time.sleep(0.01)

    def pulses(self, ch: int) -> list[PulseEvent]:
        with self._lock:
            return [e for e in self.events if e.ch == ch]

    def last_width(self, ch: int) -> int | None:
        ev = self.pulses(ch)
        return ev[-1].width_cycles if ev else None

    def command(self, line: str) -> None:
        """A harness command on its stdin (reset, power, reset_after_eeprom K, now)."""
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class RawLink:
    """Minimal request/reply client on gimbal_vbac.link.protocol (the FIL test drives bytes);
    its timeouts are in the firmware's time (the harness's clock)."""

    def __init__(self, harness: Harness):
        import serial    # pyserial, a package dependency
        self.harness = harness
        self.port = serial.Serial(harness.pty, 115200, timeout=0, exclusive=True)
        self.decoder = P.FrameDecoder()
        self.seq = 0
        self.inbox: list[tuple[P.WireFrame, float]] = []

    def send(self, msg: P.Message) -> int:
        seq = self.seq
        self.seq = (self.seq + 1) & 0xFF
        self.port.write(P.encode_frame(msg, seq))
        return seq

    def _pump(self, timeout: float) -> None:
        r, _, _ = select.select([self.port.fileno()], [], [], timeout)
        if r:
            data = self.port.read(4096)
            now = time.monotonic()
            for item in self.decoder.feed(data):
                if isinstance(item, P.WireFrame):
                    self.inbox.append((item, now))

    def reply(self, seq: int, timeout: float = 1.0) -> P.Message:
        """The reply to the frame sent with seq; timeout: seconds of firmware time."""
        t_end = self.harness.sim_ms() + timeout * 1000.0
        while True:
            # the clock first: a reply the firmware sent before the deadline is read below
            expired = self.harness.sim_ms() >= t_end
            self._pump(0.0 if expired else 0.02)
            for i, (fr, _) in enumerate(self.inbox):
                if fr.seq == seq:
                    del self.inbox[i]
                    return P.decode_message(fr)
            if expired:
                raise AssertionError(f"no reply to seq {seq} within {timeout} s of firmware "
                                     f"time")

    def request(self, msg: P.Message, timeout: float = 1.0) -> P.Message:
        return self.reply(self.send(msg), timeout)

    def drain(self) -> list[P.Message]:
        self._pump(0.0)
        out = [P.decode_message(fr) for fr, _ in self.inbox]
        self.inbox.clear()
        return out

    def close(self) -> None:
        self.port.close()


def _status(link: RawLink) -> P.Status:
    st = link.request(P.GetStatus())
    assert isinstance(st, P.Status), st
    return st


def _stream(link: RawLink, offsets, duration_s: float, period_s: float = 0.02) -> list[P.Message]:
    """Send SET_TARGETS at 50 Hz of firmware time for duration_s (firmware time); return any
    replies (NAKs) that came back."""
    replies = []
    t_end = link.harness.sim_ms() + duration_s * 1000.0
    while link.harness.sim_ms() < t_end:
        link.send(P.SetTargets(tuple(offsets)))
        link.harness.wait_sim(period_s * 1000.0)
        replies += link.drain()
    return replies


def _wait_width(h: Harness, ch: int, cycles: int, timeout: float = 2.0) -> int:
    """The pin's width once it is within a microsecond of cycles; timeout: firmware seconds."""
    def near():
        w = h.last_width(ch)
        return w if w is not None and abs(w - cycles) <= CYCLES_PER_US else None
    try:
        return h.wait_for(near, timeout * 1000.0, f"pin {ch}: width not {cycles} cycles")
    except AssertionError as e:
        raise AssertionError(f"{e}: width {h.last_width(ch)} cycles, expected {cycles} "
                             f"+- {CYCLES_PER_US}; events {h.pulses(ch)[-5:]}") from None


@pytest.fixture
def harness(avr_builds):
    _require("the firmware-in-the-loop test", _missing_sim())
    _make("sim")
    h = Harness(avr_builds["uart"])
    yield h
    h.stop()


def test_firmware_in_the_loop(harness: Harness):
    """Handshake, enable, slew-limited streaming measured on the OC1A/B/C pins, failsafe after
    host silence (latched), clear without jump, release failsafe stops the pulses."""
    link = RawLink(harness)
    try:
        link.port.write(b"\x00")                     # flush, as the host link does
        hello = link.request(P.Hello(P.PROTOCOL_VERSION), timeout=2.0)
        assert isinstance(hello, P.HelloReply), hello
        assert hello.protocol_version == P.PROTOCOL_VERSION and hello.servo_count == 3
        assert hello.fw_version == (0, 4, 0)
        assert hello.caps == P.Caps(1000, 5000, 16000) and hello.period_ms == 20
        assert (hello.hold_ms, hello.release_ms, hello.action) == (250, 3000, 0)
        assert hello.calibrations == (P.DEFAULT_CALIBRATION,) * 3 and hello.flags == 0

        st = _status(link)
        assert st.pulses_ticks == (3000, 3000, 3000) and not st.flags & P.STATUS_ENABLED
        harness.wait_sim(100)
        assert all(not harness.pulses(ch) for ch in range(3)), "pulses before ENABLE"

        assert link.request(P.Enable()) == P.Ack(P.Enable.TYPE)
        for ch in range(3):           # ENABLE starts from the commanded (centre) pulse
            _wait_width(harness, ch, 3000 * CYCLES_PER_TICK)

        # Stream setpoints; the pins must move at most one slew step per period.
        offsets = (1000, -600, 200)
        targets = tuple(3000 + o for o in offsets)
        assert not _stream(link, offsets, 0.6)
        st = _status(link)
        assert st.pulses_ticks == targets and st.flags & P.STATUS_ENABLED
        assert st.crc_errors == st.framing_errors == st.dropped == st.out_of_order == 0
        for ch, t in enumerate(targets):
            w = _wait_width(harness, ch, t * CYCLES_PER_TICK)
            print(f"pin {ch}: measured {w / CYCLES_PER_US:.4f} us for {t / 2:.1f} us commanded")
        for ch in range(3):
            ws = [e.width_cycles for e in harness.pulses(ch)]
            steps = [abs(b - a) for a, b in zip(ws, ws[1:])]
            assert max(steps, default=0) <= DEFAULT_STEP_TICKS * CYCLES_PER_TICK + 4, \
                f"pin {ch} jumped: widths {ws}"
        assert len(harness.pulses(0)) >= 1000 // DEFAULT_STEP_TICKS   # it took several periods

        # Host silence (on the firmware's clock; the last host frame was the GET_STATUS above):
        # 150 ms is within the 250 ms timeout, a further 320 ms is not.
        u0 = st.uptime_ms
        harness.wait_sim(150)
        st = _status(link)
        assert st.uptime_ms - u0 < 248, f"the host was silent {st.uptime_ms - u0} ms, not 150"
        assert not st.flags & P.STATUS_FAILSAFE, "failsafe before the 250 ms timeout"
        held = st.pulses_ticks
        u_prev = st.uptime_ms                    # the status request was host traffic
        harness.wait_sim(320)
        st = _status(link)
        assert st.uptime_ms - u_prev >= 260
        assert st.flags & P.STATUS_FAILSAFE and st.flags & P.STATUS_ENABLED   # hold: enabled
        assert st.pulses_ticks == held
        # Latched: setpoints are refused until CLEAR_FAILSAFE, also after traffic resumes.
        nak = link.request(P.SetTargets((-1000, 0, 0)))
        assert nak == P.Nak(P.SetTargets.TYPE, P.NakCode.STATE)
        assert _status(link).flags & P.STATUS_FAILSAFE
        assert all(abs(harness.last_width(ch) - p * CYCLES_PER_TICK) <= CYCLES_PER_US
                   for ch, p in enumerate(held))

        # Clear: continues from the held pulses, slew-limited, towards the new setpoint.
        n_before = len(harness.pulses(0))
        assert link.request(P.ClearFailsafe()) == P.Ack(P.ClearFailsafe.TYPE)
        assert not _status(link).flags & P.STATUS_FAILSAFE
        assert not _stream(link, (-1000, -600, 200), 0.8)
        ws = [held[0] * CYCLES_PER_TICK] + [e.width_cycles for e in harness.pulses(0)[n_before:]]
        steps = [abs(b - a) for a, b in zip(ws, ws[1:])]
        assert max(steps) <= DEFAULT_STEP_TICKS * CYCLES_PER_TICK + 4, f"jump after clear: {ws}"
        _wait_width(harness, 0, 2000 * CYCLES_PER_TICK)

        # Two-stage failsafe, hold_ms 250, release_ms 600, action release. A slow move (5 ticks
        # per period) is under way when the host goes silent: the pins stop changing when
        # stage 1 holds, and the pulses stop when stage 2 releases. Timing: the last host
        # frame is a GET_STATUS whose uptime is its arrival (firmware ms since Timer1
        # started, floored); each stage runs at a period update, 1 ms before a period start
        # (PROTOCOL.md §5): the update at u shapes the pulse rising at u + 1, so a stage at u
        # leaves u + 1 - 20 as the last pulse the update before changed (stage 1) or the last
        # pulse of all (stage 2, the outputs go off at once, inside the safe window).
        assert link.request(P.SetFailsafe(250, 600, P.FailsafeAction.RELEASE)) == \
            P.Ack(P.SetFailsafe.TYPE)
        link.send(P.SetTargets((1000, -600, 200), 5))
        t_last_frame = _status(link).uptime_ms
        harness.wait_sim(450)                             # past hold_ms, before release_ms
        moving = [e for e in harness.pulses(0) if e.width_cycles is not None]
        last_change = moving[-1]
        assert last_change.width_cycles < 4000 * CYCLES_PER_TICK - 16, "move not under way"
        assert all(e.width_cycles is not None for e in harness.pulses(0)[-3:]), \
            "released before release_ms"
        t_rise = last_change.t_ms - last_change.width_cycles / CYCLES_PER_US / 1000.0
        u_latch = t_rise - harness.timer1_ms() + 20 - 1       # firmware ms
        # u - arrival in [250, 270), arrival in [uptime, uptime + 1)
        lo, hi = u_latch - t_last_frame - 21, u_latch - t_last_frame
        print(f"hold failsafe (stage 1) latched {lo:.1f}..{hi:.1f} ms after the last host frame "
              f"(hold_ms 250)")
        assert lo <= 250 <= hi, (lo, hi)
        _wait_off(harness)                                # release_ms 600 after the frame
        # Bracket as for stage 1, from the start of the last pulse of all.
        last_rise = max(harness.pulses(ch)[-1].last_rise_ms for ch in range(3))
        u_release = last_rise - harness.timer1_ms() + 20 - 1
        lo, hi = u_release - t_last_frame - 21, u_release - t_last_frame
        print(f"release failsafe (stage 2) applied {lo:.1f}..{hi:.1f} ms after the last host "
              f"frame (release_ms 600)")
        assert lo <= 600 <= hi, (lo, hi)
        st = _status(link)
        assert st.flags & P.STATUS_FAILSAFE and not st.flags & P.STATUS_ENABLED
        assert st.failsafe_action_applied
        assert link.request(P.Enable()) == P.Nak(P.Enable.TYPE, P.NakCode.STATE)

        # Every pulse ever measured was a whole pulse inside the default calibration range.
        for ch in range(3):
            for e in harness.pulses(ch):
                if e.width_cycles is not None:
                    assert 1200 * CYCLES_PER_TICK - 16 <= e.width_cycles <= \
                        4800 * CYCLES_PER_TICK + 16, e
    finally:
        link.close()
    assert harness.proc.poll() is None, "harness exited:\n" + "\n".join(harness.lines[-20:])


async def test_firmware_in_the_loop_with_the_host_link(harness: Harness):
    """The real asyncio SerialLink against the real firmware: handshake, failsafe and
    calibration push, streaming joint targets (pulses measured on the pins), then the host
    goes away and a 'home' failsafe slews to the centre at a quarter of the speed."""
    import numpy as np

    from gimbal_vbac.config import SerialConfig, ServoConfig
    from gimbal_vbac.link.serial_link import SerialLink

    servos = (ServoConfig(name="yaw", center_pulse_us=1520.0),
              ServoConfig(name="pitch", zero_offset_deg=90.0), ServoConfig(name="roll"))
    cfg = SerialConfig(port=harness.pty, handshake_timeout_s=2.0, heartbeat_interval_s=0.05,
                       status_interval_s=0.1, hold_ms=300, release_ms=300,
                       failsafe_action="home")
    # The link's reply timeout (0.5 s) is on the wall clock, as it must be on the board; here
    # simavr may run at a fraction of real time, so it gets ten times that (the timeouts
    # themselves are tested against the simulated firmware in tests/link).
    link = SerialLink(cfg, servos, reply_timeout_s=5.0)
    hello = await link.connect()
    try:
        assert hello.protocol_version == 3 and link.stats().fw_version == "0.4.0"
        await link.enable()
        q = np.radians([5.0, 95.0, -2.5])          # offsets +100, +100, -50 ticks
        want = (3040 + 100, 3000 + 100, 3000 - 50)
        for _ in range(25):           # 50 Hz of firmware time (the link's own timers run on
            assert link.send_joint_targets(q)              # the wall clock meanwhile)
            await asyncio.to_thread(harness.wait_sim, 20)
        st = await link.get_status()
        assert st.pulses_ticks == want and st.enabled and not st.failsafe
        assert st.crc_errors == st.framing_errors == st.dropped == st.out_of_order == 0
        for ch, t in enumerate(want):
            assert abs(harness.last_width(ch) - t * CYCLES_PER_TICK) <= CYCLES_PER_US
        assert 0 < await link.ping(b"fil") < link.reply_timeout_s
    finally:
        await link.close()
    n_before = [len(harness.pulses(ch)) for ch in range(3)]
    centre = (3040, 3000, 3000)
    for ch in range(3):       # hold_ms = release_ms 300 ms, then a few quarter-speed steps
        _wait_width(harness, ch, centre[ch] * CYCLES_PER_TICK, timeout=1.5)
        ws = [want[ch] * CYCLES_PER_TICK] + \
            [e.width_cycles for e in harness.pulses(ch)[n_before[ch]:]]
        steps = [abs(b - a) for a, b in zip(ws, ws[1:])]
        assert max(steps) <= DEFAULT_STEP_TICKS // 4 * CYCLES_PER_TICK + 4, \
            f"pin {ch}: home failsafe faster than quarter speed: {ws}"


def _outputs_off(h: Harness) -> bool:
    return all(h.pulses(ch) and h.pulses(ch)[-1].width_cycles is None for ch in range(3))


def _wait_off(h: Harness, timeout: float = 1.0) -> None:
    """All three outputs stopped within timeout seconds of firmware time."""
    try:
        h.wait_for(lambda: _outputs_off(h), timeout * 1000.0, "pulses still running")
    except AssertionError as e:
        raise AssertionError(f"{e}: {[h.pulses(ch)[-2:] for ch in range(3)]}") from None


def test_preset_pulses_then_enable_starts_at_the_preset_widths(harness: Harness):
    """PRESET_PULSES while disabled (re-arming where the servos are, e.g. after a reset):
    nothing is output; after ENABLE the pins show the preset widths from the first pulse on
    (not the centres), and a setpoint is approached one slew step per period from there --
    also a SET_TARGETS sent right behind the ENABLE. Refused while enabled (NAK 4)."""
    link = RawLink(harness)
    step = DEFAULT_STEP_TICKS * CYCLES_PER_TICK + 4
    try:
        link.port.write(b"\x00")
        assert isinstance(link.request(P.Hello(P.PROTOCOL_VERSION), timeout=2.0), P.HelloReply)
        preset = (3600, 2600, 3250)                 # offsets +600, -400, +250 from 3000
        assert link.request(P.PresetPulses((600, -400, 250))) == P.Ack(P.PresetPulses.TYPE)
        st = _status(link)
        assert st.pulses_ticks == preset and not st.enabled
        harness.wait_sim(100)
        assert all(not harness.pulses(ch) for ch in range(3)), "pulses while disabled"

        assert link.request(P.Enable()) == P.Ack(P.Enable.TYPE)
        harness.wait_sim(150)                       # ~7 periods
        for ch in range(3):
            ev = harness.pulses(ch)                 # the harness reports width changes only
            assert len(ev) == 1, f"pin {ch}: the width changed after ENABLE: {ev}"
            assert abs(ev[0].width_cycles - preset[ch] * CYCLES_PER_TICK) <= CYCLES_PER_US, ev
            print(f"pin {ch}: first pulse {ev[0].width_cycles / CYCLES_PER_US:.3f} us for the "
                  f"preset {preset[ch] / 2:.1f} us")
        assert link.request(P.PresetPulses((0, 0, 0))) == \
            P.Nak(P.PresetPulses.TYPE, P.NakCode.STATE)   # enabled: SET_TARGETS is the way
        target = (3000 - 200, 3000 + 300, 3000 - 250)
        assert not _stream(link, (-200, 300, -250), 0.5)
        for ch in range(3):
            _wait_width(harness, ch, target[ch] * CYCLES_PER_TICK)
            ws = [e.width_cycles for e in harness.pulses(ch)]
            assert max(abs(b - a) for a, b in zip(ws, ws[1:])) <= step, f"pin {ch}: {ws}"
            assert len(ws) >= 1 + abs(target[ch] - preset[ch]) // DEFAULT_STEP_TICKS

        # DISABLE, preset elsewhere, ENABLE and a SET_TARGETS written back to back.
        assert link.request(P.Disable()) == P.Ack(P.Disable.TYPE)
        _wait_off(harness)
        n0 = [len(harness.pulses(ch)) for ch in range(3)]
        preset2 = (3800, 3800, 2200)
        assert link.request(P.PresetPulses((800, 800, -800))) == P.Ack(P.PresetPulses.TYPE)
        seq = link.send(P.Enable())
        link.send(P.SetTargets((0, 0, 0)))
        assert link.reply(seq) == P.Ack(P.Enable.TYPE)
        link.inbox.clear()
        for ch in range(3):
            _wait_width(harness, ch, 3000 * CYCLES_PER_TICK)
            ws = [preset2[ch] * CYCLES_PER_TICK] + \
                [e.width_cycles for e in harness.pulses(ch)[n0[ch]:]]
            steps = [abs(b - a) for a, b in zip(ws, ws[1:])]
            print(f"pin {ch}: after the back-to-back ENABLE + SET_TARGETS the first pulse is "
                  f"{ws[1] / CYCLES_PER_US:.1f} us (preset {preset2[ch] / 2:.0f} us, centre "
                  f"1500 us), largest step {max(steps) / CYCLES_PER_US:.1f} us")
            # the first pulse is the preset or one step from it (when the setpoint arrived
            # before the period update that computed it), 560 ticks or more from the centre
            assert steps[0] <= step, f"pin {ch}: the first pulse is not the preset's: {ws}"
            assert max(steps) <= step, f"pin {ch} jumped: {ws}"
    finally:
        link.close()
    assert harness.proc.poll() is None, "harness exited:\n" + "\n".join(harness.lines[-20:])


def test_watchdog_resets_a_hung_loop_and_the_next_boot_names_it(avr_builds):
    """A test build whose main loop hangs 600 ms after reset: the watchdog's interrupt (125 ms)
    leaves its marker in .noinit RAM, its reset (250 ms) restarts the firmware disabled,
    without pulses, as a new session -- and the next boot reports a watchdog reset with a new
    boot id, although the harness emulates Caterina (-b): MCUSR reads 0 and Caterina's own
    RAM is overwritten, as on an Arduino Micro."""
    _require("the watchdog test in simavr", _missing_sim())
    _make("sim", "uart-hangtest")
    h = Harness(BUILD / "gimbal_fw_uart_hang.elf", "-b")
    link = RawLink(h)
    try:
        hello = link.request(P.Hello(P.PROTOCOL_VERSION), timeout=2.0)
        assert isinstance(hello, P.HelloReply)
        assert (hello.boot_id, hello.reset_cause) == (0, P.ResetCause.POWER_ON)
        assert link.request(P.Enable()) == P.Ack(P.Enable.TYPE)
        for _ in range(10):
            link.send(P.SetTargets((400, 0, 0)))
            h.wait_sim(20)
        try:
            (t_reset, *_) = h.wait_for(h.resets, 1500, "no watchdog reset")
        except AssertionError as e:
            raise AssertionError(f"{e}:\n" + "\n".join(h.lines[-20:])) from None
        # hang at 600 ms of firmware time (the first main loop pass after it), watchdog
        # interrupt + reset 2 x 125 ms (simavr's WDT oscillator model, like the chip's, is
        # nominal)
        t_hang = 600 + h.timer1_ms()
        print(f"watchdog reset {t_reset - t_hang:.1f} ms after the hang")
        assert 250 * 0.8 <= t_reset - t_hang <= 250 * 1.3
        h.wait_sim(100)
        for ch in range(3):
            ev = h.pulses(ch)
            assert ev and ev[-1].width_cycles is None, f"pin {ch} still pulsing after reset"
        assert all(e.t_ms <= t_reset + 30 for ch in range(3) for e in h.pulses(ch))
        # the new boot (which hangs again 600 ms after its own start)
        link.decoder.reset()
        link.inbox.clear()
        hello = link.request(P.Hello(P.PROTOCOL_VERSION), timeout=1.0)
        assert (hello.boot_id, hello.reset_cause) == (1, P.ResetCause.WATCHDOG), hello
        st = _status(link)
        assert (st.boot_id, st.reset_cause) == (1, P.ResetCause.WATCHDOG) and not st.enabled
    finally:
        link.close()
        h.stop()


def test_reset_and_power_cycle_give_new_boot_ids_and_their_causes(harness: Harness):
    """Without a bootloader MCUSR tells the cause; a power cycle (RAM lost: random bytes in the
    harness) counts a cold boot in EEPROM, the high byte of the boot id."""
    link = RawLink(harness)
    try:
        seen = []
        for cmd in (None, "reset", "power", "reset"):
            if cmd:
                harness.command(cmd)
                harness.wait_sim(200)
                link.decoder.reset()
                link.inbox.clear()
            h = link.request(P.Hello(P.PROTOCOL_VERSION), timeout=2.0)
            seen.append((h.boot_id, h.reset_cause))
        R = P.ResetCause
        assert seen == [(0x000, R.POWER_ON), (0x001, R.EXTERNAL), (0x100, R.POWER_ON),
                        (0x101, R.EXTERNAL)], seen
    finally:
        link.close()


def test_eeprom_save_cut_by_a_reset_keeps_the_previous_record(harness: Harness):
    """A/B records: a reset after a few bytes of a save (the harness counts EEPROM byte
    writes, each keeping the EEPROM busy 3.4 ms as on the chip) leaves the record saved
    before in force. The save goes on in the background: the servo periods and the clock
    carry on during it (STATUS shows the save and no late period; the clock matches the
    simulated time)."""
    link = RawLink(harness)
    try:
        assert isinstance(link.request(P.Hello(P.PROTOCOL_VERSION), timeout=2.0), P.HelloReply)
        assert link.request(P.SetFailsafe(300, 3000, 0)) == P.Ack(P.SetFailsafe.TYPE)
        assert link.request(P.Enable()) == P.Ack(P.Enable.TYPE)
        seq = link.send(P.SaveCalibration())
        link.send(P.SetTargets((1000, 0, 0)))              # moves during the save
        saving = _status(link)
        assert saving.saving, "the save should still be under way (~40 x 3.4 ms)"
        assert link.reply(seq, timeout=2.0) == P.Ack(P.SaveCalibration.TYPE)
        link.inbox.clear()
        harness.sim_ms()               # the harness's lines up to the ACK are read
        writes = [ln for ln in harness.lines if ln.startswith("eeprom ")]
        t_first, t_last = float(writes[1].split()[3]), float(writes[-1].split()[3])
        moved = [e for e in harness.pulses(0) if e.width_cycles and t_first < e.t_ms < t_last]
        print(f"save: {len(writes) - 1} bytes in {t_last - t_first:.0f} ms, the pulse changed "
              f"{len(moved)} times meanwhile")
        assert t_last - t_first > 100 and len(moved) >= 3  # the servos moved during the save
        st = _status(link)
        assert not st.saving and st.calibration_from_eeprom and st.late_periods == 0
        # the firmware clock is the simulated time since Timer1 started: nothing was lost
        harness.sim_ms()               # the rx0 line of that GET_STATUS is read
        rx = [float(ln.split()[1]) for ln in harness.lines if ln.startswith("rx0 ")]
        assert abs(st.uptime_s * 1000 - (rx[-1] - harness.timer1_ms())) < 1.0, (st, rx[-1])
        # Save again with other settings, cut after 5 of its byte writes.
        assert link.request(P.SetFailsafe(400, 3000, 0)) == P.Ack(P.SetFailsafe.TYPE)
        harness.command("reset_after_eeprom 5")
        harness.sim_ms()               # the command is read before the save starts
        link.send(P.SaveCalibration())
        harness.wait_for(harness.resets, 1000, "no reset during the save")
        harness.wait_sim(200)          # the new boot is up
        link.decoder.reset()
        link.inbox.clear()
        hello = link.request(P.Hello(P.PROTOCOL_VERSION), timeout=2.0)
        assert hello.reset_cause == P.ResetCause.EXTERNAL and hello.calibration_from_eeprom
        assert hello.hold_ms == 300, "the interrupted save must leave the previous record"
        # An uninterrupted save of the new settings wins at the next boot.
        assert link.request(P.SetFailsafe(500, 3000, 0)) == P.Ack(P.SetFailsafe.TYPE)
        assert link.request(P.SaveCalibration(), timeout=2.0) == P.Ack(P.SaveCalibration.TYPE)
        harness.command("reset")
        harness.wait_sim(200)
        link.decoder.reset()
        link.inbox.clear()
        assert link.request(P.Hello(P.PROTOCOL_VERSION), timeout=2.0).hold_ms == 500
    finally:
        link.close()


def test_boot_marker_lies_outside_the_ram_caterina_uses(avr_builds):
    """.noinit (the boot identity the watchdog interrupt marks) must survive Caterina's own
    start-up: its .data/.bss from 0x100 (well under 128 bytes), the top of the stack, the
    boot key at 0x800 -- what sim/harness.c -b overwrites."""
    out = subprocess.run(["avr-nm", "-S", str(avr_builds["usb"])], capture_output=True,
                         text=True, check=True).stdout
    (line,) = [ln for ln in out.splitlines() if "boot_mark" in ln]
    addr, size = int(line.split()[0], 16) - 0x800000, int(line.split()[1], 16)
    assert 0x180 <= addr and addr + size <= 0x0800


# ---- the simulated firmware's timing is the C firmware's (issue 14) ---------------------------

UART_MS_PER_BYTE = 0.18715   # simavr 1.6 delivers a byte to UDR1 every 187 us (measured)


def _timed_stream(seed: int) -> list[tuple[float, P.Message]]:
    """(delimiter time in firmware ms, message): setpoints (slews, max_step, rates), HOME,
    a switch to 333 Hz and back, a failsafe hold after host silence and its clear. Every
    delimiter lands mid-millisecond, so the period update it falls before is unambiguous;
    frames are far enough apart not to queue on the UART."""
    rng = random.Random(seed)
    out = [(5.5, P.Hello(P.PROTOCOL_VERSION)), (7.5, P.Enable())]

    def setpoints(t0, t1, gap):
        t = t0
        while t < t1:
            t = math.floor(t + rng.uniform(*gap)) + rng.uniform(0.3, 0.7)
            kind = rng.random()
            offs = tuple(rng.randrange(-700, 701) for _ in range(3))
            if kind < 0.5:
                m = P.SetTargets(offs)
            elif kind < 0.75:
                m = P.SetTargets(offs, rng.randrange(10, 120))
            else:
                m = P.SetTargets(offs, 0, tuple(rng.randrange(-3000, 3001) for _ in range(3)))
            out.append((t, m))
        return t

    t = setpoints(20, 400, (6, 40))
    out.append((math.floor(t + 15) + 0.5, P.Home()))
    out.append((math.floor(t + 60) + 0.5, P.SetFramePeriod(3)))
    t = setpoints(t + 62, t + 260, (4.5, 9))     # a frame takes up to 3.7 ms on the UART
    out.append((math.floor(t + 5) + 0.5, P.SetFramePeriod(20)))
    t = setpoints(t + 7, t + 200, (6, 40))
    # silence: the failsafe latches after 250 ms and holds; then clear and go on
    out.append((math.floor(t + 330) + 0.5, P.ClearFailsafe()))
    setpoints(t + 332, t + 520, (6, 40))
    return out


class _PinModel(SimulatedFirmware):
    """The simulated firmware, recording what its pins would show: (period start, pulses,
    enabled) at every period update."""

    def reset(self, *args, **kwargs):
        super().reset(*args, **kwargs)
        self.pins = []

    def _period_update(self, start_ms):
        super()._period_update(start_ms)
        self.pins.append((start_ms, self.pulses_ticks, self.enabled))


def _changes_without_first(events):
    """Width changes only: drop the first pulse after the outputs come on (its start depends
    on the output-switch window, which the protocol model does not describe)."""
    out, first = [], True
    for t, w in events:
        if w is None:
            first = True
            continue
        if first:
            first = False
            continue
        out.append((t, w))
    return out


@pytest.mark.parametrize("seed", [1, 2])
def test_simulated_firmware_times_pulse_changes_as_the_c_firmware(avr_builds, seed):
    """One timed byte stream into the C firmware in simavr and into the Python simulated
    firmware: every pulse width change on the three pins happens at the same time (within
    0.1 ms) with the same width. The shared vectors cover bytes; this covers time."""
    _require("the timing comparison in simavr", _missing_sim())
    _make("sim")
    stream = _timed_stream(seed)
    chunks, seq = [], 0
    for t_delim, msg in stream:
        wire = P.encode_frame(msg, seq)
        seq = (seq + 1) % 256
        chunks.append((t_delim - UART_MS_PER_BYTE * len(wire), wire))
    stop_ms = stream[-1][0] + 100
    run = scripted.run_scripted(str(BUILD / "harness"), str(avr_builds["uart"]), chunks, stop_ms)
    assert len(run.rx0_ms) == len(chunks), "every frame's delimiter read once"
    # the precondition of an unambiguous comparison: delimiters clear of whole milliseconds
    worst = max(abs(t - math.floor(t) - 0.5) for t in run.rx0_ms)
    assert worst <= 0.35, f"delimiters {worst + 0.5:.2f} ms into a millisecond: re-measure " \
                          f"UART_MS_PER_BYTE"
    model = _PinModel()
    for t, (_, wire) in zip(run.rx0_ms, chunks):
        model.advance_to(math.floor(t))
        model.receive(wire)
    model.advance_to(int(stop_ms))
    for ch in range(3):
        want, last = [], None
        for start, pulses, enabled in model.pins:
            if not enabled:
                last = None
                continue
            if last is not None and pulses[ch] != last:
                want.append((float(start), pulses[ch]))
            last = pulses[ch]
        got = _changes_without_first(run.changes.get(ch, []))
        assert len(got) == len(want), (ch, got[:5], want[:5])
        dt = [g[0] - w[0] for g, w in zip(got, want)]
        assert [g[1] for g in got] == [w[1] for w in want], ch
        print(f"[seed {seed}] pin {ch}: {len(got)} width changes, times equal within "
              f"{max(map(abs, dt)) * 1000:.1f} us")
        assert max(map(abs, dt)) <= 0.1, (ch, max(dt), min(dt))
    periods = {round(b[0] - a[0]) for a, b in zip(model.pins, model.pins[1:])}
    assert periods == {3, 20}                      # both frame rates were exercised
