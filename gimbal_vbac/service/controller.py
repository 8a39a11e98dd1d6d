"""The one-process controller: frame source -> vision -> control law -> serial link, telemetry out.

One asyncio task runs the loop; per frame it tracks the features (:mod:`vision`), runs the
state machine, computes the setpoint (:mod:`control`) and streams it (:mod:`link`). The same
:class:`Controller` runs on the board (V4L2 camera, USB serial, wall clock) and in the
simulator (rendered camera, simulated firmware behind a real pty, virtual clock): only the
source, the link's port and the clock differ.

States (telemetry.State):

    IDLE ──(auto_lock | hold)──> ACQUIRE ──(enough corners)──> HOLD <──> RECOVER
      ^                                                          │   (too few inliers: hold
      └───────────── release ────────────────────────────────────┘    the setpoint, replenish,
    HOME: slew to the home pose, then ACQUIRE (auto_lock) or IDLE.     re-lock via the homography)
    FAULT: camera or link lost: no setpoints (the firmware's failsafe takes over), the
           tracker keeps its reference; back to RECOVER/HOLD when both are up again.

Control modes (centre, slew, DCT; docs/modes.md) live in :class:`modes.runner.ModeRunner`
(``Controller.modes``): it decides per frame whether a mode drives the setpoint, through the
controller's :class:`modes.runner.ModeHost` side (core, tracker, clock, state).

Time: every frame carries its capture stamp (``Frame.t_capture_s``) on the controller clock;
the law integrates with the time between processed frames and predicts with the measured
capture-to-write latency.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import logging
import math
import signal
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import cv2
import numpy as np

from ..camera.model import CameraModel
from ..clock import Clock
from ..link.clocksync import FirmwareClockSync
from ..config import Config, replace_in
from ..control.core import ControlCore, rotation_error_deg
from ..control.output import ControlOutput
from ..camera.frames import Frame, SourceError, read_frame
from ..link import protocol as P
from ..link.ports import LinkError
from ..link.serial_link import SerialLink
from ..modes import TargetError
from ..modes.runner import ModeRunner
from .recorder import STAGES, Recorder
from ..link.units import pulse_us_to_angle, servo_arrays
from ..telemetry import Command, CommandKind, CommandResult, LinkStatus, State, Telemetry
from ..vision.tracker import FeatureTracker, LockError, TrackResult
from ..ident.drift import DriftWatch
from ..ident.plant_file import apply_plant_file, load_plant_file, plant_timing_model
from .commands import COMMANDS, RequestError
from .supervisor import FrameGate, FreezeDetector, ResumeLimiter
from .loop_health import LoopHealth, freeze_startup_heap

log = logging.getLogger(__name__)

STATE_NAMES = tuple(s.value for s in State)
_STATE_INDEX = {s: i for i, s in enumerate(State)}

# A source that delivers nothing for this many frame periods has failed (the V4L2 grabber
# reopens the device by itself; we only stop streaming meanwhile).
CAMERA_TIMEOUT_FRAMES = 10
# A longer gap between two processed frames is handled as a fault: the setpoints after it are
# rate-limited (control.resume_speed_deg_s). About 7 frames at 45 fps.
FRAME_GAP_S = 0.15
# Frame waits are sliced so the loop keeps feeding the systemd watchdog (WatchdogSec=2).
READ_SLICE_S = 0.25
# Homing speed of the host-side slew to the home pose (the firmware slews too).
HOME_SPEED_RAD_S = math.radians(90.0)
HOME_DONE_RAD = math.radians(0.2)
# Display-only telemetry (preview image, latency p95): small and refreshed at most at 10 Hz,
# so the loop never pays for the display.
PREVIEW_SIZE = (80, 60)
PREVIEW_PERIOD_S = 0.1
LATENCY_WINDOW = 90          # frames (~2 s at 45 fps) for the p95 latency
_EYE3 = np.eye(3)


@dataclass
class RunStats:
    """Counters of one run (reported by `sim --report` and telemetry)."""

    frames: int = 0
    frames_dropped: int = 0
    locks: int = 0
    reacquisitions: int = 0      # RECOVER -> HOLD, and new references after a RECOVER timeout
    recover_timeouts: int = 0    # RECOVER that did not re-lock in control.recover_timeout_s
    faults: int = 0              # entries into FAULT
    camera_faults: int = 0       # lost or frozen
    camera_freezes: int = 0
    link_faults: int = 0         # lost, failsafe latched, firmware reset
    firmware_failsafes: int = 0  # a latched failsafe seen while streaming
    frames_stale: int = 0        # dropped: the capture stamp did not increase
    t_first_frame: Optional[float] = None
    t_last_frame: Optional[float] = None
    # capture -> write latencies of the last 10 min at 45 fps (bounded: a list grew
    # ~1 kB/s, ~95 MB a day on the board)
    latencies_ms: deque = field(default_factory=lambda: deque(maxlen=27000))
    # how late the event loop ran a 10 ms timer (docs/performance.md, "Loop health")
    loop_health: LoopHealth = field(default_factory=LoopHealth)

    def loop_hz(self) -> float:
        if self.frames < 2 or self.t_first_frame is None or self.t_last_frame is None:
            return 0.0
        span = self.t_last_frame - self.t_first_frame
        return (self.frames - 1) / span if span > 0 else 0.0


class Controller:
    """The controller; also a telemetry.ControllerHandle for the socket server and the UI.

    source: a FrameSource (``read`` in a thread) or an async source with ``aread``.
    link: a SerialLink (its own reconnects) or None (vision only, for replays).
    clock: the time base of the source's capture stamps.
    frame_hook(frame, result, record): called after each frame (the simulator's ground truth).
    """

    def __init__(self, cfg: Config, source: Any, link: Optional[SerialLink], clock: Clock, *,
                 camera: CameraModel, recorder: Optional[Recorder] = None,
                 notifier: Any = None, frame_hook: Optional[Callable] = None,
                 config_path: Optional[str] = None):
        # the law's model of the loop from the identified plant (docs/identify.md); the
        # config loader has validated the file
        self.plant_file = load_plant_file(cfg.control.plant_file) \
            if cfg.control.plant_file else None
        if self.plant_file is not None:
            cfg = apply_plant_file(cfg, self.plant_file)
        self._drift = DriftWatch(self.plant_file) if self.plant_file is not None else None
        self.cfg = cfg
        self.source = source
        self.link = link
        self.clock = clock
        self.config_path = config_path
        self.tracker = FeatureTracker(camera, tuple(source.size), cfg.processing, cfg.detector,
                                      cfg.tracker)
        self.K_proc = self.tracker.camera.K
        self.core = ControlCore(cfg)
        if self.plant_file is not None:
            # one response and delay per servo (the config's keys hold their means)
            self.core.set_timing_model(plant_timing_model(self.plant_file))
        self.recorder = recorder if recorder is not None else Recorder(state_names=STATE_NAMES)
        self.notifier = notifier
        self.frame_hook = frame_hook
        self.stats = RunStats()
        self.state = State.IDLE
        self.state_log: list[tuple[float, str, str]] = []   # (controller time, state, why)
        # faults noticed without a state change (stale frames), for the sim's report
        self.events: deque[tuple[float, str, str]] = deque(maxlen=1000)
        self.message = ""
        self._cal = servo_arrays(cfg.servos)
        self._home = np.radians(cfg.kinematics.home_deg)
        self._stop = asyncio.Event()
        self._commands: deque[tuple[Command, asyncio.Future]] = deque()
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="grab")
        self._init_loop_state(cfg, link)
        # control modes (docs/modes.md): the mode controllers work on capture pixels
        size = tuple(int(v) for v in source.size)
        self.camera_capture = camera if tuple(camera.size) == size else camera.scaled_to(*size)
        self.modes = ModeRunner(self, self.camera_capture)
        self._snap = Telemetry(state=self.state, gains=self.core.gains, law=self.core.law,
                               joint_lower_deg=cfg.kinematics.joint_lower_deg,
                               joint_upper_deg=cfg.kinematics.joint_upper_deg,
                               q_deg=tuple(cfg.kinematics.home_deg),
                               image_size=self.tracker.down.processing_size)

    def _init_loop_state(self, cfg: Config, link: Optional[SerialLink]) -> None:
        """The loop's bookkeeping: frame timing, camera and link health, the fault and resume
        state, latency and preview windows, the firmware clock."""
        self._t_prev_capture: Optional[float] = None
        self._last_frame_t: Optional[float] = None
        self._camera_ok = True
        self._camera_frozen = False
        self._frame_gate = FrameGate()
        self._freeze = FreezeDetector()
        self._resume = ResumeLimiter(math.radians(cfg.control.resume_speed_deg_s))
        self._t_recover: Optional[float] = None       # when RECOVER was entered
        self._last_sent_q: Optional[np.ndarray] = None   # the last setpoint written (rad)
        self._t_armed = -math.inf                     # when the firmware was last armed
        self._naks_state = 0                          # NAK STATE seen so far
        self._link_was_up = False
        self._link_ready = link is None     # cleared failsafe + enabled after (re)connect
        self._link_task: Optional[asyncio.Task] = None
        self._arming = False                  # inside a link bring-up exchange
        self._fault_reason = ""
        self._resume_state = State.ACQUIRE
        self._latency = deque(maxlen=LATENCY_WINDOW)
        self._loop_dt = deque(maxlen=45)
        self._last_preview_t = -math.inf
        self._preview: Optional[np.ndarray] = None
        self._latency_p95 = math.nan
        self._clock_sync = FirmwareClockSync()
        self._last_status_t: Optional[float] = None
        self._last_out: Optional[ControlOutput] = None
        self._last_result: Optional[TrackResult] = None
        self._index_prev = -1
        self._move_to: Optional[np.ndarray] = None    # move_joints target (state HOME)
        self._last_image: Optional[np.ndarray] = None

    # ------------------------------------------------------------------ handle API

    def snapshot(self) -> Telemetry:
        return self._snap

    async def command(self, cmd: Command) -> CommandResult:
        """Queue an operator command; it is applied between two frames by the loop."""
        fut = asyncio.get_running_loop().create_future()
        self._commands.append((cmd, fut))
        if self._stop.is_set():
            return CommandResult(False, "controller is stopping")
        try:
            return await asyncio.wait_for(asyncio.shield(fut), 5.0)
        except asyncio.TimeoutError:
            return CommandResult(False, "controller did not apply the command within 5 s")

    def request_stop(self) -> None:
        """SIGINT/SIGTERM: finish the current frame, hold the servos, close the link."""
        self._stop.set()

    def stop_on_signals(self) -> None:
        """SIGINT and SIGTERM call :meth:`request_stop` (only from the main thread)."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self.request_stop)
            except (NotImplementedError, RuntimeError):   # not the main thread (tests)
                pass

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    @property
    def link_arming(self) -> bool:
        """The link is being brought up or re-armed right now (handshake, failsafe clear,
        enable): a request/reply exchange, not a wait. The virtual-time simulator holds time
        still meanwhile, so the outcome does not depend on how fast the machine is."""
        return self._arming

    # ------------------------------------------------------------------ for the modes (ModeHost)

    @property
    def link_ready(self) -> bool:
        return self._link_ready

    @property
    def last_image(self) -> Optional[np.ndarray]:
        return self._last_image

    def count_lock(self) -> None:
        self.stats.locks += 1

    # ------------------------------------------------------------------ main loop

    async def run(self, duration_s: Optional[float] = None) -> RunStats:
        """Run until request_stop(), a STOP command, the source ends, or ``duration_s`` passes
        on the controller clock. Servos hold and the link is closed on the way out."""
        t_start = self.clock.now()
        freeze_startup_heap()       # no full collection of the start-up heap during the run
        self.stats.loop_health.start()
        started = self._try_start_source()
        backoff = self.cfg.camera.reopen_backoff_min_s
        t_retry = t_start + backoff
        try:
            if self.link is not None:
                self._link_task = asyncio.get_running_loop().create_task(self._keep_link(),
                                                                         name="link-setup")
            self.set_state(State.ACQUIRE if self.cfg.control.auto_lock else State.IDLE, "started")
            if self.notifier is not None and self.link is None:
                self.notifier.ready("vision only")
            while not self._stop.is_set():
                if duration_s is not None and self.clock.now() - t_start >= duration_s:
                    break
                if self.link is not None and self.link.fatal_error is not None:
                    raise self.link.fatal_error
                if not started:
                    # The camera was missing at start: FAULT, retry with back-off, and keep
                    # the watchdog fed meanwhile (sleep in slices shorter than WatchdogSec/2).
                    if self.clock.now() >= t_retry:
                        started = self._try_start_source()
                        backoff = min(2 * backoff, self.cfg.camera.reopen_backoff_max_s)
                        t_retry = self.clock.now() + backoff
                    if not started:
                        await self.clock.sleep(min(READ_SLICE_S, max(0.0, t_retry - self.clock.now())))
                        self._apply_commands()
                        self._tick_idle()
                        continue
                frame = await self._next_frame()
                self._apply_commands()
                if frame is None:
                    continue
                await self._process(frame)
                await asyncio.sleep(0)      # let the link write and the socket publish
        finally:
            await self._shutdown()
        return self.stats

    def _try_start_source(self) -> bool:
        try:
            self.source.start()
        except SourceError as exc:
            self._camera_lost(str(exc))
            return False
        return True

    async def _shutdown(self) -> None:
        self.stats.loop_health.stop()
        # Hold: stop streaming (the firmware keeps the last target, then its failsafe holds).
        for cmd, fut in self._commands:
            if not fut.done():
                fut.set_result(CommandResult(False, "controller stopped"))
        self._commands.clear()
        if self._link_task is not None:
            self._link_task.cancel()
            try:
                await self._link_task
            except (asyncio.CancelledError, Exception):
                pass
        if self.link is not None:
            await self.link.close()
        self.source.stop()
        self._executor.shutdown(wait=False)
        if self.notifier is not None:
            self.notifier.stopping()

    async def _next_frame(self) -> Optional[Frame]:
        timeout = min(READ_SLICE_S, CAMERA_TIMEOUT_FRAMES / self.cfg.camera.fps)
        try:
            frame = await read_frame(self.source, timeout, self._executor)
        except SourceError as exc:
            self._camera_lost(str(exc))
            self._tick_idle()
            return None
        if frame is None:
            if getattr(self.source, "finished", False):
                log.info("frame source finished")
                self._stop.set()
                return None
            since = self.clock.now() - (self._last_frame_t if self._last_frame_t is not None
                                        else self.clock.now())
            if since > CAMERA_TIMEOUT_FRAMES / self.cfg.camera.fps:
                self._camera_lost(f"no frame for {since:.2f} s")
            self._tick_idle()
            return None
        self._last_frame_t = self.clock.now()
        if not self._camera_ok:
            self._camera_ok = True
            log.info("camera back")
            self.message = "camera back"
        return frame

    def _tick_idle(self) -> None:
        """Between frames (camera fault): keep the watchdog fed and telemetry fresh."""
        self._check_link()
        self._publish_snapshot(None, None)

    # ------------------------------------------------------------------ faults

    def _camera_lost(self, reason: str) -> None:
        if self._camera_ok:
            self._camera_ok = False
            self.stats.camera_faults += 1
            log.warning("camera lost: %s", reason)
            self._enter_fault(f"camera: {reason}")

    def _check_frozen(self, frame: Frame, res: TrackResult) -> None:
        """A camera repeating its image, or an image not following the servos, is a camera
        fault (not a disturbance for the law to cancel): FAULT until the image changes."""
        # (tracked features only: an unlocked tracker re-detects every frame)
        centroid = res.px.mean(axis=0) if res.locked and res.n else None
        q_est = self.core.servo.at(frame.t_capture_s - self.core.camera_latency_s)
        frozen = self._freeze.observe(frame.t_capture_s, frame.image, q_est, centroid)
        if frozen and not self._camera_frozen:
            self._camera_frozen = True
            self.stats.camera_freezes += 1
            self.stats.camera_faults += 1
            log.warning("camera frozen: %s", self._freeze.reason)
            self._enter_fault(f"camera frozen: {self._freeze.reason}")
        elif not frozen and self._camera_frozen and self._freeze._t_same_since is None:
            self._camera_frozen = False
            self._freeze.reset()
            log.info("camera unfrozen")
            self.message = "camera images change again"

    def _check_firmware(self) -> None:
        """A latched failsafe (STATUS flag, or setpoints NAKed for the state) while we stream:
        FAULT, and re-arm from the servos' held pose."""
        if not self._link_ready or not self.link.connected:
            return
        s = self.link.stats()
        naks = s.naks.get(P.NakCode.STATE, 0)
        new_naks, self._naks_state = naks - self._naks_state, naks
        status = s.last_status
        latched = status is not None and status.failsafe and \
            s.last_status_t_mono is not None and s.last_status_t_mono > self._t_armed
        if latched or new_naks > 0:
            why = "failsafe latched" if latched else "setpoints refused (NAK state)"
            self.stats.firmware_failsafes += 1
            self.stats.link_faults += 1
            self._link_ready = False
            log.warning("firmware: %s", why)
            self._enter_fault(f"firmware: {why}")
            self._start_arming("link-rearm")

    def _start_arming(self, name: str) -> None:
        if self._link_task is None or self._link_task.done():
            self._link_task = asyncio.get_running_loop().create_task(self._keep_link(), name=name)

    def _enter_fault(self, reason: str) -> None:
        if self.state is not State.FAULT:
            self._resume_state = State.RECOVER if self.tracker.locked else (
                State.ACQUIRE if self.state is not State.IDLE else State.IDLE)
            self.modes.fault(reason)
            self.stats.faults += 1
            self.set_state(State.FAULT, reason)
        self._fault_reason = reason

    def _sync_firmware_clock(self) -> None:
        """Feed each new STATUS (its clock, round trip, period) to the clock sync; give the
        servo model the grid."""
        s = self.link.stats()
        if s.last_status is None or s.last_status_t_mono == self._last_status_t:
            return
        self._last_status_t = s.last_status_t_mono
        # round-trip-timed: the GET_STATUS write time and the STATUS arrival (docs/link.md)
        self._clock_sync.add_status(s.last_status_t_sent, s.last_status_t_mono, s.last_status)
        grid = self._clock_sync.period_grid()
        if grid is not None:
            self.core.servo.set_period_grid(*grid, transport_s=self.cfg.control.feedforward.transport_delay_s)

    def _check_link(self) -> None:
        if self.link is None:
            return
        self._sync_firmware_clock()
        self._check_firmware()
        up = self.link.connected and self._link_ready
        if self._link_was_up and not self.link.connected:
            self._link_ready = False
            self._clock_sync.reset()          # a reconnect may be a reset board: new clock
            self.core.servo.clear_period_grid()
            self.stats.link_faults += 1
            reason = self.link.stats().last_error or "link lost"
            log.warning("serial link lost: %s", reason)
            self._enter_fault(f"serial: {reason}")
            self._start_arming("link-resume")
        self._link_was_up = self.link.connected and self._link_ready
        self._maybe_resume(up)

    def _maybe_resume(self, link_up: bool) -> None:
        """Out of FAULT once camera and link are both fine; the setpoints then approach the
        law's from the held pose at control.resume_speed_deg_s."""
        if self.state is State.FAULT and self._camera_ok and not self._camera_frozen and \
                (link_up or self.link is None):
            self.set_state(self._resume_state, "resumed")
            self._resume.arm(self.core.q_sent)   # where the servos hold
            self.modes.resume()

    async def _keep_link(self) -> None:
        """Connect (retrying with back-off), then clear a latched failsafe and enable.

        The SerialLink reconnects by itself once connected; this task runs again after each
        loss to re-arm the firmware (a latched failsafe is never cleared by the link alone).
        """
        try:
            await self._keep_link_loop()
        finally:
            self._arming = False

    async def _keep_link_loop(self) -> None:
        link = self.link
        backoff = self.cfg.serial.reconnect_backoff_min_s
        first = not link.connected and link.stats().connects == 0
        while not self._stop.is_set():
            try:
                if first:
                    self._arming = True
                    await link.connect()
                    first = False
                else:
                    self._arming = False
                    await link.wait_connected(None)
                    self._arming = True
                hello = link.hello
                q_start = await self._arm_firmware(link)
                self.core.reset(q_start, self.clock.now())
                self._t_armed = self.clock.now()
                self._link_ready = True
                self._link_was_up = True
                self._arming = False
                self.message = f"firmware {hello.fw_version_str if hello else '?'} ready"
                log.info("link up: %s", self.message)
                if self.notifier is not None:
                    self.notifier.ready(self.message)
                return
            except LinkError as exc:
                self._arming = False
                if exc.fatal:
                    log.error("%s", exc)
                    link.fatal_error = exc
                    return
                if self.state is not State.FAULT:
                    self.stats.link_faults += 1
                    self._enter_fault(f"serial: {exc}")
                if self.notifier is not None:
                    self.notifier.ready(f"FAULT: {exc}")   # boot must not hang on a missing board
                log.warning("link: %s (retry in %.1f s)", exc, backoff)
                await self.clock.sleep(backoff)
                backoff = min(2 * backoff, self.cfg.serial.reconnect_backoff_max_s)

    async def _arm_firmware(self, link: SerialLink) -> np.ndarray:
        """Clear a latched failsafe and enable, starting from the servos' actual pose: the
        firmware's held pulses, or -- when it was reset and lost them while disabled -- the
        last setpoint we sent (the servos stayed there; PRESET makes the firmware start from
        it instead of its centre pulses). Returns that pose (rad, clipped to the limits)."""
        status = await link.get_status()
        q = pulse_us_to_angle(np.asarray(status.pulses_us, float), self._cal)
        if status.failsafe:
            await link.clear_failsafe()
        if not status.enabled and self._last_sent_q is not None:
            # reset (or disabled): the firmware's pulses are its centres, not where the servos
            # stayed; start from where our model says they are
            q = np.clip(self.core.servo.at(self.clock.now()), self.core.wrist.lower_rad,
                        self.core.wrist.upper_rad)
            await link.preset(q)
        await link.enable()
        self._naks_state = link.stats().naks.get(P.NakCode.STATE, 0)
        return np.clip(q, self.core.wrist.lower_rad, self.core.wrist.upper_rad)

    # ------------------------------------------------------------------ per frame

    async def _process(self, frame: Frame) -> None:
        t_start = self.clock.now()
        w0 = time.perf_counter()
        st = self.stats
        if not self._frame_gate.admit(frame.t_capture_s, t_start):
            st.frames_stale = self._frame_gate.stale       # dropped, counted, not processed
            self.events.append((self.clock.now(), "stale_frame", f"frame {frame.index}"))
            if st.frames_stale == 1 or st.frames_stale % 100 == 0:
                log.warning("frame %d: capture stamp %.4f s not after the last one; dropped "
                            "(%d so far)", frame.index, frame.t_capture_s, st.frames_stale)
            return
        if st.t_first_frame is None:
            st.t_first_frame = frame.t_capture_s
        if self._index_prev >= 0 and frame.index > self._index_prev + 1:
            st.frames_dropped += frame.index - self._index_prev - 1
        self._index_prev = frame.index
        st.frames += 1
        st.t_last_frame = frame.t_capture_s
        if self._t_prev_capture is not None:
            period = frame.t_capture_s - self._t_prev_capture
            self._loop_dt.append(period)            # for the smoothed loop rate in telemetry
            if period > FRAME_GAP_S and self.state is not State.FAULT:
                # frames were missing (dropped, stale, a stalled host): the hand moved
                # meanwhile; approach the law's setpoint as after a fault, not as a jump
                self._resume.arm(self.core.q_sent)   # where the servos hold
        else:
            period = 1.0 / self.cfg.camera.fps
        dt = min(max(period, 1e-4), 0.5)
        self._t_prev_capture = frame.t_capture_s

        res = self.tracker.update(frame)
        self._last_image = frame.image
        w1 = time.perf_counter()
        self._check_frozen(frame, res)
        self._check_link()
        out = self._control_step(res, frame, dt)
        if self._resume.active:
            # (a frame period at most: after a gap, dt spans the gap, not the step being sent)
            out = self.core.adopt_sent(self._resume.apply(out,
                                                          min(dt, 1.0 / self.cfg.camera.fps)))
        w2 = time.perf_counter()

        sent = False
        if self.state is not State.FAULT and self.link is not None and self._link_ready:
            hold = self.core.servo.write_holdoff_s(self.clock.now(),
                                                   self.cfg.control.feedforward.write_margin_s)
            if hold > 0:
                await self.clock.pause(hold)        # (< 2 write_margin_s: ServoEstimate)
            if self.link is not None and self._link_ready:      # (still, after the wait)
                sent = self.link.send_joint_targets(out.q_cmd_rad, out.q_rate_rad_s)
        t_write = self.clock.now()
        if sent:
            # what went out (a command run during the hold-off may have reset the core)
            self.core.commanded(t_write, out.q_cmd_rad, out.q_rate_rad_s)
            self._last_sent_q = out.q_cmd_rad
        w3 = time.perf_counter()
        latency_ms = (t_write - frame.t_capture_s) * 1e3
        if sent:
            self._latency.append(latency_ms)
            st.latencies_ms.append(latency_ms)
        self._last_out, self._last_result = out, res
        stage_ms = {"grab": max(0.0, (t_start - frame.t_capture_s) * 1e3),
                    "track": (w1 - w0) * 1e3, "undistort": res.times.model_ms,
                    "control": (w2 - w1) * 1e3, "link": (w3 - w2) * 1e3}
        self._record(frame, res, out, latency_ms if sent else math.nan, stage_ms)
        # The setpoint is out and recorded: the estimators wait for whatever fell due
        # meanwhile (the link's timers, socket clients), so the loop is never held for the
        # whole frame step at once (docs/performance.md, section 7).
        await self.clock.yield_to_loop()
        self.core.background(self.clock.now())      # estimators, off the capture -> write path
        self._watch_drift()

    def _watch_drift(self) -> None:
        """The online loop estimate against the plant file: a change of state is logged and
        becomes the operator message (the file is never changed)."""
        if self._drift is None:
            return
        est = self.core.loop_estimate()
        if est is None:
            return
        e, converged = est
        line = self._drift.update(e.camera_latency_s, e.servo_lag_s, converged, e.updates)
        if line is not None:
            (log.warning if self._drift.drift else log.info)("%s", line)
            self.message = line

    def loop_estimate_report(self) -> dict:
        """The online estimate at the end of a run, for the sim report (JSON-able)."""
        est = self.core.loop_estimate()
        out: dict = {"plant_file": self.cfg.control.plant_file, "estimating": est is not None}
        if est is not None:
            e, converged = est
            out.update(camera_latency_s=e.camera_latency_s, servo_lag_s=e.servo_lag_s,
                       servo_natural_hz=e.servo_natural_hz, converged=converged,
                       updates=e.updates, evaluations=e.evaluations)
        out["plant_drift"] = self._drift.text if self._drift is not None and \
            self._drift.drift else None
        return out

    def _record(self, frame: Frame, res: TrackResult, out: ControlOutput, latency_ms: float,
                stage_ms: dict) -> None:
        """The frame's recorder row (handed to ``frame_hook``), then the telemetry snapshot;
        ``latency_ms`` is NaN when no setpoint was sent."""
        rec = self.recorder.next_slot()
        rec["t_s"] = frame.t_capture_s
        rec["frame_index"] = frame.index
        rec["state"] = _STATE_INDEX[self.state]
        rec["n_features"] = res.n
        err_px = self._error_px(res)
        # H_cur_to_ref is in normalized coordinates: for a rotating camera it is R up to scale.
        err_deg = rotation_error_deg(res.H_cur_to_ref, _EYE3) \
            if (res.locked and res.H_cur_to_ref is not None) else math.nan
        rec["error_px"] = err_px
        rec["error_deg"] = err_deg
        rec["q_cmd_deg"] = np.degrees(out.q_cmd_rad)
        rec["q_dot_deg_s"] = np.degrees(out.q_dot_rad_s)
        rec["latency_ms"] = latency_ms
        rec["stage_ms"] = [stage_ms[s] for s in STAGES]
        if self.frame_hook is not None:
            self.frame_hook(frame, res, rec)
        self._publish_snapshot(frame, res, out=out, err_px=err_px, err_deg=err_deg,
                               latency_ms=latency_ms, stage_ms=stage_ms)

    def _error_px(self, res: TrackResult) -> float:
        if not res.locked or res.n == 0:
            return math.nan
        f = math.sqrt(self.K_proc[0, 0] * self.K_proc[1, 1])
        d = res.xy_norm - res.xy_desired_norm
        return float(math.sqrt(np.mean(np.sum(d * d, axis=1))) * f)

    def _control_step(self, res: TrackResult, frame: Frame, dt: float) -> ControlOutput:
        """The state transitions, then exactly one law or mode gives this frame's setpoint.

        A slew or DCT servoing in progress runs its own states (the mode runner); otherwise
        the state machine runs first (it may lock, re-lock, lose the view, step the homing
        move), then the active mode drives (centring a target) or the hold law does.
        """
        mode_owns_frame = self.modes.owns_state(self.state)   # decided at the frame's start
        law_may_act = True
        if not mode_owns_frame:
            law_may_act = self._transition(res, frame, dt)
        out = self.modes.step(res, frame, dt, mode_owns_frame)
        if out is not None:
            return out
        if self.state is State.HOLD and law_may_act:
            return self.core.step(res.xy_norm, res.xy_desired_norm, frame.t_capture_s,
                                  self.clock.now(), dt)
        return self.core.hold()       # IDLE, ACQUIRE, RECOVER, HOME, FAULT, a fresh lock

    def _transition(self, res: TrackResult, frame: Frame, dt: float) -> bool:
        """One frame of the state machine; False when the hold law must not act on this
        frame (the reference was taken on it)."""
        s = self.state
        if s is State.ACQUIRE:
            # Lock only when the servos can act on it (a reference taken while the link is
            # still coming up would be a view we cannot hold).
            if res.n >= self.cfg.detector.min_acquire and self._link_ready:
                try:
                    res = self.tracker.lock()
                except LockError as exc:
                    log.debug("lock: %s", exc)
                else:
                    self.stats.locks += 1
                    self.core.reset(self.core.q_cmd, frame.t_capture_s)
                    self.set_state(State.HOLD, f"locked on {res.n} features")
                    self.modes.locked(res)
                    return False
        elif s is State.HOLD:
            # (a centre target has its own lost/search handling: the centre law drives)
            if not self.modes.centring and (res.lost or not res.locked):
                self.set_state(State.RECOVER, f"only {res.n_inliers} features")
        elif s is State.RECOVER:
            if res.locked and not res.lost:
                self.stats.reacquisitions += 1
                self.core.reset(self.core.q_cmd, frame.t_capture_s)
                self.set_state(State.HOLD, f"re-locked on {res.n} features")
            elif self.clock.now() - self._t_recover >= self.cfg.control.recover_timeout_s:
                # the old reference cannot be found again: take a new one where we are (the
                # setpoint held meanwhile, so the view has not drifted)
                self.stats.recover_timeouts += 1
                self.stats.reacquisitions += 1
                self.tracker.unlock()
                self.set_state(State.ACQUIRE, f"not re-locked within "
                                              f"{self.cfg.control.recover_timeout_s:g} s: a new "
                                              f"reference at the current view")
        elif s is State.HOME:
            self._home_step(frame, dt)
        return True

    def _home_step(self, frame: Frame, dt: float) -> None:
        """The host-side homing (or move_joints) move: one speed-limited step per frame."""
        q = self.core.q_cmd
        goal = self._home if self._move_to is None else self._move_to
        step = np.clip(goal - q, -HOME_SPEED_RAD_S * dt, HOME_SPEED_RAD_S * dt)
        self.core.reset(q + step, frame.t_capture_s)
        if np.max(np.abs(goal - self.core.q_cmd)) < HOME_DONE_RAD:
            if self._move_to is not None:
                self._move_to = None
                self.set_state(State.IDLE, "move done")
            else:
                self.set_state(State.ACQUIRE if self.cfg.control.auto_lock else State.IDLE,
                               "home reached")

    def move_joints(self, q_rad) -> None:
        """Host-side joint move (as homing) to ``q_rad`` (clamped), then IDLE (the sim's
        --slew-yaw-deg points the gimbal away with it)."""
        self.tracker.unlock()
        self._move_to = np.clip(np.asarray(q_rad, float), self.core.wrist.lower_rad,
                                self.core.wrist.upper_rad)
        self.set_state(State.HOME, "moving")

    # ------------------------------------------------------------------ commands

    def _apply_commands(self) -> None:
        while self._commands:
            cmd, fut = self._commands.popleft()
            try:
                result = self._apply(cmd)
            except Exception as exc:      # a bad command must never take the loop down
                log.exception("command %s failed", cmd.kind)
                result = CommandResult(False, f"{cmd.kind.value}: {exc}")
            if asyncio.iscoroutine(result):
                # an exchange with the firmware: its answer is the command's
                task = asyncio.get_running_loop().create_task(result, name=f"cmd-{cmd.kind.value}")
                task.add_done_callback(lambda t, fut=fut, kind=cmd.kind: self._finish(t, fut, kind))
            elif not fut.done():
                fut.set_result(result)

    @staticmethod
    def _finish(task: asyncio.Task, fut: asyncio.Future, kind: CommandKind) -> None:
        if fut.done():
            return
        if task.cancelled():
            fut.set_result(CommandResult(False, f"{kind.value}: cancelled"))
        elif task.exception() is not None:
            fut.set_result(CommandResult(False, f"{kind.value}: {task.exception()}"))
        else:
            fut.set_result(task.result())

    def _apply(self, cmd: Command) -> CommandResult:
        """Dispatch by the command table: refused in the states it does not allow, else its
        ``cmd_<kind>`` handler with the arguments checked by its schema."""
        spec = COMMANDS[cmd.kind]
        if self.state not in spec.states:
            return CommandResult(False, f"in FAULT ({self._fault_reason})"
                                 if self.state is State.FAULT else f"not in state {self.state.value}")
        try:
            args = spec.validate(cmd.args, self.cfg)
        except RequestError as exc:
            return CommandResult(False, f"{cmd.kind.value}: {exc}")
        return getattr(self, spec.handler_name)(args)

    def cmd_stop(self, args: dict) -> CommandResult:
        self._stop.set()
        return CommandResult(True, "stopping")

    def cmd_set_gains(self, args: dict) -> CommandResult:
        self.core.set_gains(args["lambda0"], args["lambda_inf"], args["slope"])
        return CommandResult(True, f"gains {args['lambda0']:g}/{args['lambda_inf']:g}/"
                                   f"{args['slope']:g}")

    def cmd_set_feedforward(self, args: dict) -> CommandResult:
        """Live tuning of control.feedforward: the law's own values, the latency model of
        the core's servo estimate, and the config the modes and clock sync read (the modes'
        horizon reads it per frame; a mode controller already built keeps the filter_hz of
        its disturbance fit until the next mode starts)."""
        before = self.cfg.control.feedforward
        ff = dataclasses.replace(before, **args)
        self.cfg = self.modes.cfg = replace_in(self.cfg, "control.feedforward", ff)
        self.core.servo.delay_s = ff.actuation_delay_s
        if any(getattr(ff, k) != getattr(before, k) for k in
               ("camera_latency_s", "servo_lag_s", "servo_natural_hz", "servo_damping")):
            # a new timing from the operator (a gain alone must not replace a plant file's
            # per-servo model with the section's one response)
            self.core.camera_latency_s = ff.camera_latency_s
            self.core.servo.lag_s = ff.servo_lag_s
            self.core.servo.set_response(ff.servo_natural_hz, ff.servo_damping)
        if hasattr(self.core.law_impl, "set_params"):
            self.core.law_impl.set_params(ff)
        return CommandResult(True, "feedforward " + ", ".join(f"{k} {v:g}" for k, v in args.items()))

    def cmd_set_pid(self, args: dict) -> CommandResult:
        pid = dataclasses.replace(self.cfg.control.pid, **args)
        self.cfg = self.modes.cfg = replace_in(self.cfg, "control.pid", pid)
        if hasattr(self.core.law_impl, "pid"):
            self.core.law_impl.pid = pid          # PidLaw reads it every frame
        return CommandResult(True, "pid " + ", ".join(f"{k} {v:g}" for k, v in args.items()))

    def cmd_jog(self, args: dict) -> CommandResult:
        """Move one joint by hand: the lock and the mode are dropped (the operator sees the
        gimbal is not holding), then a speed-limited move (as homing) ends in IDLE."""
        self.modes.stop("jog")
        start = self._move_to if (self._move_to is not None and self.state is State.HOME) \
            else self.core.q_cmd
        q = np.array(start, float)
        q[args["joint"]] += math.radians(args["delta_deg"])
        self.move_joints(q)
        self.message = "jogging (not holding)"
        return CommandResult(True, f"jog joint {args['joint']} by {args['delta_deg']:+g} deg "
                                   f"(not holding)")

    def law_params(self) -> dict:
        """The active law's tunables, by config key (telemetry law_params); cached per
        config and gains (the tuning commands replace self.cfg), not rebuilt per frame."""
        key = (id(self.cfg), self.core.gains)
        cached = getattr(self, "_law_params_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        c = self.cfg.control
        if self.core.law == "feedforward":
            params = dataclasses.asdict(c.feedforward)
        elif self.core.law == "pid":
            params = dataclasses.asdict(c.pid)
        else:
            params = dict(zip(("lambda0", "lambda_inf", "slope"), self.core.gains))
        self._law_params_cache = (key, params)
        return params

    def cmd_enable(self, args: dict):
        if self.link is None or not self.link.connected:
            return CommandResult(False, "no serial link")
        return self._enable()

    async def _enable(self) -> CommandResult:
        """ENABLE from where the servos are, and say what the firmware answered."""
        try:
            q = await self._arm_firmware(self.link)
        except LinkError as exc:
            return CommandResult(False, f"enable: {exc}")
        self.core.reset(q, self.clock.now())
        self._t_armed = self.clock.now()
        self._link_ready = True
        return CommandResult(True, "servos on (firmware enabled)")

    def cmd_disable(self, args: dict):
        if self.link is None or not self.link.connected:
            return CommandResult(False, "no serial link")
        self._link_ready = False
        return self._firmware_command(self.link.disable(), "servos off (firmware disabled)")

    def cmd_clear_failsafe(self, args: dict):
        if self.link is None or not self.link.connected:
            return CommandResult(False, "no serial link")
        return self._firmware_command(self.link.clear_failsafe(),
                                      "failsafe cleared (the firmware holds; enable to move)")

    async def _firmware_command(self, exchange, ok_message: str) -> CommandResult:
        try:
            await exchange
        except LinkError as exc:
            return CommandResult(False, str(exc))
        return CommandResult(True, ok_message)

    def cmd_hold(self, args: dict) -> CommandResult:
        if not self._frames_arriving():
            return CommandResult(False, "hold: no frames from the camera")
        dct = self.modes.hold_requested()
        if dct is not None:
            return dct
        if self.tracker.locked:
            return CommandResult(True, "already holding")
        try:
            self.tracker.lock()
        except LockError as exc:
            self.set_state(State.ACQUIRE, "hold requested")
            return CommandResult(True, f"acquiring: {exc}")
        self.stats.locks += 1
        self.core.reset(self.core.q_cmd, self.clock.now())
        self.set_state(State.HOLD, "hold")
        note = self.modes.locked(self._last_result)
        return CommandResult(True, f"holding; {note}" if note else "holding")

    def cmd_release(self, args: dict) -> CommandResult:
        self.modes.stop("release")
        self.tracker.unlock()
        if self.state is State.FAULT:
            # the fault is not over: released means IDLE once it is
            self._resume_state = State.IDLE
            return CommandResult(True, f"released (still in FAULT: {self._fault_reason})")
        self.set_state(State.IDLE, "released")
        return CommandResult(True, "released")

    def _frames_arriving(self) -> bool:
        if not self._camera_ok or self._camera_frozen or self._last_frame_t is None:
            return False
        return self.clock.now() - self._last_frame_t <= CAMERA_TIMEOUT_FRAMES / self.cfg.camera.fps

    def cmd_reacquire(self, args: dict) -> CommandResult:
        self.modes.stop("reacquire")
        self.tracker.unlock()
        self.set_state(State.ACQUIRE, "re-acquire")
        return CommandResult(True, "acquiring")

    def cmd_home(self, args: dict) -> CommandResult:
        self.modes.stop("home")
        self._move_to = None
        self.tracker.unlock()
        self.set_state(State.HOME, "homing")
        return CommandResult(True, "homing")

    def cmd_select_target(self, args: dict) -> CommandResult:
        if self.modes.mode != "centre":
            self.modes.set_mode("centre", self._last_result)
        rect = args.get("rect_px")
        try:
            msg = self.modes.acquire_target(self._last_result, rect)
        except TargetError as exc:
            return CommandResult(False, f"select_target: {exc}")
        if self.state is not State.HOLD:
            if not self.tracker.locked:
                try:
                    self.tracker.lock()
                    self.stats.locks += 1
                except LockError:
                    pass          # centring works on the floating tracker's ids too
            self.core.reset(self.core.q_cmd, self.clock.now())
            self.set_state(State.HOLD, msg)
        return CommandResult(True, msg)

    def cmd_set_mode(self, args: dict) -> CommandResult:
        return self.modes.cmd_set_mode(args, self._last_result)

    def cmd_save_view(self, args: dict) -> CommandResult:
        return self.modes.cmd_save_view(args)

    def cmd_goto_view(self, args: dict) -> CommandResult:
        return self.modes.cmd_goto_view(args)

    def cmd_list_views(self, args: dict) -> CommandResult:
        return self.modes.cmd_list_views(args)

    def cmd_delete_view(self, args: dict) -> CommandResult:
        return self.modes.cmd_delete_view(args)

    def cmd_set_attitude(self, args: dict) -> CommandResult:
        return self.modes.cmd_set_attitude(args)

    def cmd_set_follow(self, args: dict) -> CommandResult:
        return self.modes.cmd_set_follow(args)

    # ------------------------------------------------------------------ telemetry

    def set_state(self, state: State, why: str) -> None:
        """Enter ``state`` (logged with the reason, kept in state_log); ``why`` becomes the
        operator message either way."""
        if state is not self.state:
            log.info("%s -> %s (%s)", self.state.value, state.value, why)
            if state is State.RECOVER:
                self._t_recover = self.clock.now()
            self.state = state
            self.state_log.append((self.clock.now(), state.value, why))
        self.message = why

    def _publish_snapshot(self, frame: Optional[Frame], res: Optional[TrackResult], *,
                          out: Optional[ControlOutput] = None, err_px: float = math.nan,
                          err_deg: float = math.nan, latency_ms: float = math.nan,
                          stage_ms: Optional[dict] = None) -> None:
        now = self.clock.now()
        prev = self._snap
        span = sum(self._loop_dt)
        loop_hz = len(self._loop_dt) / span if span > 0 else 0.0
        if frame is not None and now - self._last_preview_t >= PREVIEW_PERIOD_S:
            # The display-only figures (preview image, latency p95) at the UI's rate at most:
            # the percentile alone cost as much per frame as half the control law.
            self._last_preview_t = now
            self._preview = cv2.resize(frame.image, PREVIEW_SIZE, interpolation=cv2.INTER_AREA)
            self._latency_p95 = float(np.percentile(self._latency, 95)) if self._latency else math.nan
        preview, p95 = self._preview, self._latency_p95
        stall_max_ms, stall_p99_ms = self.stats.loop_health.window(time.monotonic())
        link = self._link_status()
        o = out or self._last_out
        r = res
        pts = des = None
        if r is not None and r.n:
            pts = self.tracker.down.to_processing(r.px).astype(np.float32)
            des = self.tracker.desired_px(r).astype(np.float32) if r.locked else None
            if des is not None:
                des = self.tracker.down.to_processing(des).astype(np.float32)
        self._snap = Telemetry(
            t_s=now, frame_index=frame.index if frame is not None else prev.frame_index,
            state=self.state, loop_hz=loop_hz if frame is not None else prev.loop_hz,
            latency_ms=latency_ms, latency_p95_ms=p95, stage_ms=stage_ms or {},
            n_features=r.n if r is not None else 0, error_px=err_px, error_deg=err_deg,
            q_deg=tuple(np.degrees(o.q_cmd_rad)) if o is not None else prev.q_deg,
            q_dot_deg_s=tuple(np.degrees(o.q_dot_rad_s)) if o is not None else (0.0, 0.0, 0.0),
            joint_lower_deg=prev.joint_lower_deg, joint_upper_deg=prev.joint_upper_deg,
            at_limit=tuple(bool(x) for x in o.at_limit) if o is not None else (False,) * 3,
            gains=self.core.gains, law=self.core.law, law_params=self.law_params(), link=link,
            image_size=self.tracker.down.processing_size, points_px=pts, desired_px=des,
            preview=preview, message=self.message,
            loop_stall_max_ms=stall_max_ms, loop_stall_p99_ms=stall_p99_ms,
            **self._estimate_telemetry(),
            **self.modes.telemetry(now, tuple(int(v) for v in self.source.size),
                                   self.tracker.down.to_processing))
        if self.notifier is not None:
            self.notifier.update(self._snap)

    def _estimate_telemetry(self) -> dict:
        law = self.core.law_impl
        guard = {"law_level": law.level_name, "guard_events": law.guard_event_count} \
            if hasattr(law, "guard_event_count") else {}
        est = self.core.loop_estimate()
        if est is None:
            return guard
        e, converged = est
        return {"est_camera_latency_ms": e.camera_latency_s * 1e3,
                "est_servo_lag_ms": e.servo_lag_s * 1e3,
                "est_servo_natural_hz": e.servo_natural_hz if e.servo_natural_hz is not None
                else math.nan,
                "est_converged": converged, "est_updates": e.updates,
                "plant_drift": self._drift.text if self._drift is not None else "", **guard}

    def _link_status(self) -> LinkStatus:
        if self.link is None:
            return LinkStatus(error="no link (vision only)")
        s = self.link.stats()
        st = s.last_status
        return LinkStatus(connected=s.connected, port=s.port, firmware_version=s.fw_version or "",
                          enabled=bool(st.enabled) if st else False,
                          failsafe=bool(st.failsafe) if st else False,
                          frames_sent=s.frames_sent, naks=sum(s.naks.values()),
                          crc_errors=st.crc_errors if st else 0,
                          rtt_ms=(s.rtt_last_s * 1e3) if s.rtt_last_s is not None else math.nan,
                          error=s.last_error or "")
