"""Closed-loop simulation harness: the controller against a simulated gimbal, over a real pty.

The controller (gimbal_vbac.service.controller.Controller) runs unchanged; only its frame source, its
serial port and its clock are simulated:

- the serial link opens a real pty (through a stable symlink, so it can be "unplugged" and
  reopened like /dev/gimbal-arduino); the other end is served by the simulated firmware
  (gimbal_vbac.sim.firmware.SimulatedFirmware), byte for byte the protocol of the real one;
- the firmware's commanded pulses drive the servo physics (gimbal_vbac.sim.servos), sampled
  at its servo periods (20 ms, or servos_frame_hz), delivered at each period start, and the true joint angles drive the rendered camera;
- time is virtual (:class:`VirtualSimSource`): the harness moves the clock from one event to
  the next (a frame's delivery, a timer of the link), so a run is as fast as the machine
  allows and identical for the same seed; or real (:class:`RealtimeSimTarget`) for demos.

Fault injection (tests): ``unplug_camera`` / ``unplug_serial`` at scheduled virtual times.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import math
import os
import tempfile
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..clock import VirtualClock
from ..config import Config
from ..camera.frames import Frame, SourceStats
from .firmware import SimulatedFirmware
from ..link.protocol import TICKS_PER_US
from ..link.units import angle_to_pulse_us, servo_arrays
from .servos import ServoPhysics
from .world import SimWorld

log = logging.getLogger(__name__)

DRAIN_TIMEOUT_S = 2.0           # wall-clock wait for the pty to deliver what the link wrote


def _ms(t_s: float) -> int:
    """Virtual seconds -> firmware milliseconds (floor; 1e-9 s guards float sums)."""
    return int(math.floor(t_s * 1000.0 + 1e-6))


def run_firmware_until(fw: SimulatedFirmware, servos, delivered_ms: int, t: float,
                       epoch_ms: int = 0) -> int:
    """Run the firmware and the servo physics up to time t (s), as the pins do.

    A servo period's pulse is computed 1 ms before the period starts (PROTOCOL.md §5) and
    reaches the servo at the period start, its rising edge, where it holds for the whole
    period, whatever the period length (``servos_frame_hz``). ``delivered_ms``: the start of
    the last period whose pulse the servos got (0 at first, firmware ms); returns the new
    one. ``epoch_ms``: the simulation time (ms) of the firmware's clock 0 (its last reset).
    """
    while True:
        start = fw.last_period_start_ms if fw.last_period_start_ms > delivered_ms \
            else fw.next_period_start_ms
        if (start + epoch_ms) / 1000.0 > t + 1e-9:
            break
        servos.advance_to((start + epoch_ms) / 1000.0)
        fw.advance_to(start)              # runs the update at start - 1 if it has not run
        if fw.enabled:
            servos.command(np.asarray(fw.pulses_us, float))
        delivered_ms = start
    servos.advance_to(t)
    fw.advance_to(max(_ms(t) - epoch_ms, fw.now_ms))
    return delivered_ms


class SimPty:
    """The firmware's end of a pty, published at a stable symlink path.

    ``unplug`` closes the master side (the host sees the port vanish: reads fail with EIO)
    and removes the link; ``replug`` creates a fresh pty behind the same path.
    """

    def __init__(self, directory: str | os.PathLike | None = None):
        self._tmp = None
        if directory is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="gimbal-sim-")
            directory = self._tmp.name
        self.path = str(Path(directory) / "ttyGIMBAL")
        self.master_fd: Optional[int] = None
        self._slave_fd: Optional[int] = None
        self.replug()

    @property
    def plugged(self) -> bool:
        return self.master_fd is not None

    def replug(self) -> None:
        if self.master_fd is not None:
            return
        master, slave = os.openpty()
        tty.setraw(slave)                 # no echo, no CR/LF mangling of binary frames
        os.set_blocking(master, False)
        tmp = self.path + ".new"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.path)
        self.master_fd, self._slave_fd = master, slave

    def unplug(self) -> None:
        if self.master_fd is None:
            return
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        os.close(self.master_fd)
        os.close(self._slave_fd)
        self.master_fd = self._slave_fd = None

    def read(self) -> bytes:
        if self.master_fd is None:
            return b""
        try:
            return os.read(self.master_fd, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:     # no process has the slave open right now
                return b""
            raise

    def write(self, data: bytes) -> None:
        if self.master_fd is None or not data:
            return
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.master_fd, view)
            except BlockingIOError:
                time.sleep(0.0005)
                continue
            except OSError as exc:
                if exc.errno == errno.EIO:
                    return
                raise
            view = view[n:]

    def close(self) -> None:
        self.unplug()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None


# The kinds of `sim --inject KIND@T[+DUR]` and the FaultPlan field each fills; DUR defaults.
INJECT_KINDS = {"camera-unplug": ("camera", 1.0), "camera-freeze": ("freeze", 1.0),
                "serial-unplug": ("serial", 1.0), "firmware-reset": ("reset", 0.0),
                "host-stall": ("stall", 0.5), "stamps-backwards": ("stamps_back", 0.5)}


@dataclass
class FaultPlan:
    """Scheduled fault injection: (start_s, duration_s) windows on the virtual clock.

    camera: the camera is unplugged (no frames, reads fail); serial: the pty vanishes;
    freeze: the camera delivers its last image again and again with fresh stamps; reset: the
    firmware resets with the port open (duration unused); stall: the controller's event loop
    is blocked (no frames processed, no bytes written); stamps_back: frames arrive stamped
    half a second in the past.
    """

    camera: tuple[tuple[float, float], ...] = ()
    serial: tuple[tuple[float, float], ...] = ()
    freeze: tuple[tuple[float, float], ...] = ()
    reset: tuple[tuple[float, float], ...] = ()
    stall: tuple[tuple[float, float], ...] = ()
    stamps_back: tuple[tuple[float, float], ...] = ()

    STAMPS_BACK_S = 0.5

    @staticmethod
    def active(windows, t: float) -> bool:
        return any(a <= t < a + d for a, d in windows)

    @classmethod
    def parse(cls, specs) -> tuple["FaultPlan", list[tuple[str, float, float]]]:
        """``KIND@T[+DUR]`` strings -> (plan, [(kind, t_s, dur_s)]); ValueError naming the
        bad spec and what was expected."""
        fields: dict[str, list] = {}
        injected = []
        for spec in specs:
            kind, at, rest = spec.partition("@")
            if kind not in INJECT_KINDS or not at:
                raise ValueError(f"expected KIND@T[+DUR] with KIND one of "
                                 f"{', '.join(INJECT_KINDS)}, got {spec!r}")
            field, default = INJECT_KINDS[kind]
            t_text, plus, dur_text = rest.partition("+")
            try:
                t = float(t_text)
                dur = float(dur_text) if plus else default
            except ValueError:
                raise ValueError(f"{spec!r}: expected T and DUR in simulated seconds "
                                 f"(e.g. {kind}@3+1)") from None
            if not (math.isfinite(t) and t >= 0 and math.isfinite(dur) and dur >= 0):
                raise ValueError(f"{spec!r}: expected T >= 0 and DUR >= 0 s")
            if field == "reset" and plus:
                raise ValueError(f"{spec!r}: {kind} is an instant, expected {kind}@T "
                                 f"without +DUR")
            if field != "reset" and dur <= 0:
                raise ValueError(f"{spec!r}: {kind} needs a duration > 0 s")
            fields.setdefault(field, []).append((t, dur))
            injected.append((kind, t, dur))
        return cls(**{k: tuple(sorted(v)) for k, v in fields.items()}), injected


class VirtualSimSource:
    """Frame source of the virtual-time simulation; the controller awaits :meth:`aread`.

    Between two frames it moves the virtual clock through every pending timer deadline of
    the controller's tasks (the link's heartbeats and status polls, back-off sleeps), running
    the firmware and the servo physics up to each point first, so every byte the host sends
    is handled at the virtual time it was sent.
    """

    def __init__(self, world: SimWorld, cfg: Config, clock: VirtualClock, *,
                 processing_s: float, faults: FaultPlan | None = None,
                 pty: SimPty | None = None, firmware: SimulatedFirmware | None = None):
        self.world = world
        self.cfg = cfg
        self.clock = clock
        self.processing_s = float(processing_s)
        self.faults = faults or FaultPlan()
        self.camera = world.make_virtual_camera()
        self.servos = world.make_servos(0.0)
        self.fw = firmware or SimulatedFirmware()
        self.pty = pty or SimPty()
        self.link = None                  # set by the runner: the SerialLink, for byte counts
        self.hold_time = lambda: False    # set by the runner: True while the host is mid-exchange
        self._rx_bytes = 0
        self._lost_bytes = 0              # written by the host into a pty that was unplugged
        self._tx_bytes = 0                # written by the firmware to the host
        self._rx_base = 0                 # host bytes_received not from this harness's writes
        self._delivered_ms = 0            # start of the last servo period delivered (ms)
        self._t_world = 0.0
        self._reader_fd: Optional[int] = None
        self.serial_unplugs = 0
        self.camera_unplugs = 0
        self._frozen_image: Optional[np.ndarray] = None
        self._fw_epoch_ms = 0
        self._stalls_done: set = set()
        self._resets_done: set = set()
        self._started = False

    def place_gimbal(self, q_rad: np.ndarray) -> None:
        """Start the simulated servos and firmware at joint angles q_rad (rad) instead of the
        home pose (before the run)."""
        self.servos = ServoPhysics(self.cfg, 0.0, q_rad, plant=self.world.plant)
        pulse_us, _ = angle_to_pulse_us(np.asarray(q_rad, float), servo_arrays(self.cfg.servos))
        self.fw.place_servos([int(round(TICKS_PER_US * float(p))) for p in pulse_us])

    # ---- FrameSource-like API used by the controller ----

    @property
    def size(self) -> tuple[int, int]:
        return self.camera.size

    @property
    def stats(self) -> SourceStats:
        return self.camera.stats

    def start(self) -> None:
        self._started = True
        self._attach_reader()

    def stop(self) -> None:
        self._detach_reader()
        self.pty.close()

    async def aread(self, timeout_s: float) -> Optional[Frame]:
        await self._settle()
        deadline = time.monotonic() + DRAIN_TIMEOUT_S
        while self.hold_time() and time.monotonic() < deadline:
            await asyncio.sleep(0.0005)
            await self._settle()
        t_now = self.clock.now()
        await self._host_stall(t_now)
        t_now = self.clock.now()
        if self.camera.unplugged:
            # no frames: time still passes, a frame period per read (the firmware's failsafe
            # and the link's timers run on), until the replug brings frames back
            t_target = t_now + 1.0 / self.camera.fps
        else:
            # after a gap the next frame's stamp may lie in the past: never go back in time
            t_next = max(self.camera.next_capture_time(), t_now)
            t_target = t_next if t_next - t_now <= timeout_s + 1e-12 else t_now + timeout_s
        await self._run_timers_until(t_target)
        self._advance_world(t_target)
        self.clock.set(t_target)
        self._apply_faults(t_target)
        frame = self.camera.advance(t_target, self.servos.q_at)   # SourceError when unplugged
        if frame is not None:
            # The controller's processing takes processing_s of virtual time: everything it
            # stamps and writes for this frame happens then.
            # (after a host stall the newest frame is older than now: it is processed now)
            self.clock.set(max(self.clock.now(), frame.t_capture_s + self.processing_s))
            frame = self._faulty_frame(frame)
        return frame

    def _faulty_frame(self, frame: Frame) -> Frame:
        """A frozen camera repeats its image; a clock fault stamps frames in the past."""
        t = frame.t_capture_s
        if FaultPlan.active(self.faults.freeze, t):
            if self._frozen_image is None:
                self._frozen_image = frame.image
                log.info("sim: camera frozen at %.3f s", t)
            frame = Frame(self._frozen_image, t, frame.index)
        elif self._frozen_image is not None:
            self._frozen_image = None
            log.info("sim: camera unfrozen at %.3f s", t)
        if FaultPlan.active(self.faults.stamps_back, t):
            frame = Frame(frame.image, t - FaultPlan.STAMPS_BACK_S, frame.index)
        return frame

    async def _host_stall(self, t_now: float) -> None:
        """A stall of the controller's loop starting by now: the world (firmware, servos,
        camera) runs on for its duration while the host does nothing -- no bytes, no timers."""
        for a, d in self.faults.stall:
            if a <= t_now < a + d and (a, d) not in self._stalls_done:
                self._stalls_done.add((a, d))
                log.info("sim: host stalled %.3f s from %.3f s", d, t_now)
                self._advance_world(a + d)
                self.clock.set(a + d)
                return

    # ---- virtual time ----

    async def _run_timers_until(self, t_target: float) -> None:
        for _ in range(10000):
            d = self.clock.next_deadline()
            if d > t_target:
                return
            self._advance_world(d)
            self.clock.set(d)
            self._apply_faults(d)
            await self._settle()
        raise RuntimeError("simulation harness: timer storm (more than 10000 deadlines per frame)")

    def _advance_world(self, t: float) -> None:
        """Run the firmware periods and the servo physics up to virtual time t (s)."""
        if t < self._t_world:
            return
        self._delivered_ms = run_firmware_until(self.fw, self.servos, self._delivered_ms, t,
                                                self._fw_epoch_ms)
        self._t_world = t

    # ---- the pty ----

    def _attach_reader(self) -> None:
        if self.pty.master_fd is not None and self._reader_fd is None:
            asyncio.get_running_loop().add_reader(self.pty.master_fd, self._on_readable)
            self._reader_fd = self.pty.master_fd

    def _detach_reader(self) -> None:
        if self._reader_fd is not None:
            try:
                asyncio.get_running_loop().remove_reader(self._reader_fd)
            except (RuntimeError, ValueError):
                pass
            self._reader_fd = None

    def _on_readable(self) -> None:
        data = self.pty.read()
        if not data:
            return
        self._rx_bytes += len(data)
        t = self.clock.now()
        self._advance_world(t)
        reply = self.fw.receive(data)
        self.pty.write(reply)
        self._tx_bytes += len(reply)

    async def _settle(self) -> None:
        """Let the host's coroutines run until no byte moves: a request sent at this virtual
        instant is answered, and its follow-ups sent, before time goes on (determinism)."""
        last = None
        for _ in range(200):
            for _ in range(3):
                await asyncio.sleep(0)
            await self._drain()
            st = self.link.stats() if self.link is not None else None
            now = (st.bytes_sent, st.bytes_received) if st is not None else None
            if now == last:
                return
            last = now
        raise RuntimeError("simulation harness: the link kept talking for 200 rounds at one instant")

    async def _drain(self) -> None:
        """Wait (wall clock) until the firmware has read every byte the host has written and
        the host has read every reply, so both sides see each byte at the virtual time it
        was sent, whatever the pty's own timing."""
        if self.link is None or not self.pty.plugged:
            return
        deadline = time.monotonic() + DRAIN_TIMEOUT_S
        while True:
            st = self.link.stats()
            if self._rx_bytes + self._lost_bytes < st.bytes_sent:
                self._on_readable()
            elif st.bytes_received - self._rx_base >= self._tx_bytes or not self.link.connected:
                return
            if time.monotonic() > deadline:
                # bytes written into a pty that has since been replaced are gone
                self._lost_bytes = max(0, st.bytes_sent - self._rx_bytes)
                self._rx_base = st.bytes_received - self._tx_bytes
                return
            await asyncio.sleep(0.0002)

    def _apply_faults(self, t: float) -> None:
        for a, _ in self.faults.reset:
            if a <= t and a not in self._resets_done:
                self._resets_done.add(a)
                log.info("sim: firmware reset at %.3f s (port open)", t)
                self.fw.reset()           # its clock restarts at 0 now
                self._fw_epoch_ms = _ms(t)
                self._delivered_ms = 0
        cam_off = FaultPlan.active(self.faults.camera, t)
        if cam_off and not self.camera.unplugged:
            self.camera_unplugs += 1
            log.info("sim: camera unplugged at %.3f s", t)
            self.camera.unplug()
        elif not cam_off and self.camera.unplugged:
            log.info("sim: camera plugged back at %.3f s", t)
            self.camera.replug()
        ser_off = FaultPlan.active(self.faults.serial, t)
        if ser_off and self.pty.plugged:
            self.serial_unplugs += 1
            log.info("sim: serial unplugged at %.3f s", t)
            self._detach_reader()
            self.pty.unplug()
        elif not ser_off and not self.pty.plugged:
            log.info("sim: serial plugged back at %.3f s", t)
            self.pty.replug()
            if self.link is not None:
                st = self.link.stats()
                self._lost_bytes = st.bytes_sent - self._rx_bytes
                self._rx_base = st.bytes_received - self._tx_bytes
            self._attach_reader()


class RealtimeSimTarget:
    """Wall-clock counterpart for ``--realtime``: a thread serves the pty with the simulated
    firmware and steps the servo physics at its servo periods; the SimCamera renders from the
    physics. Time base: seconds since :meth:`start` (the camera's clock too)."""

    def __init__(self, world: SimWorld, pty: SimPty | None = None):
        self.world = world
        self.servos = world.make_servos(0.0)
        self.fw = SimulatedFirmware()
        self.pty = pty or SimPty()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._t0 = None
        self._thread: Optional[threading.Thread] = None
        self._delivered_ms = 0

    @property
    def path(self) -> str:
        return self.pty.path

    def now(self) -> float:
        return time.monotonic() - self._t0

    def q_at(self, t_s: float) -> np.ndarray:
        with self._lock:
            return self.servos.q_at(t_s)

    def start(self, t0_mono: float) -> None:
        self._t0 = t0_mono
        self._thread = threading.Thread(target=self._run, name="sim-firmware", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import select
        while not self._stop.is_set():
            t = self.now()
            # wake at the next period update (1 ms before its period starts) or start
            next_p = (self.fw.next_period_start_ms - 1) / 1000.0
            if self.fw.last_period_start_ms > self._delivered_ms:
                next_p = self.fw.last_period_start_ms / 1000.0
            fd = self.pty.master_fd
            r, _, _ = select.select([fd], [], [], max(0.0, next_p - t))
            with self._lock:
                self._delivered_ms = run_firmware_until(self.fw, self.servos, self._delivered_ms,
                                                        self.now())
                if r:
                    data = self.pty.read()
                    if data:
                        self.pty.write(self.fw.receive(data))

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        self.pty.close()
