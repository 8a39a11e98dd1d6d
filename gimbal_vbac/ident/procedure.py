"""The identification run: excite, track, record, fit (docs/identify.md).

:class:`Identifier` runs on a frame source, a :class:`~gimbal_vbac.link.serial_link.SerialLink`
and a clock -- the same code on the board (V4L2 camera, the Arduino over USB, the wall clock)
and in the simulator (rendered camera, simulated firmware behind a pty, the virtual clock;
:mod:`gimbal_vbac.ident.rig`), as the controller does.

1. the link comes up (failsafe cleared, enabled) and the gimbal holds where it is: the
   start pose is the firmware's pulses; every excitation is about it;
2. the texture check: the tracker must find ``MIN_FEATURES`` corners, or it refuses;
3. the stillness check: ``STILL_S`` with the servos still; the view must not turn by more
   than ``STILL_LIMIT_DEG`` (the base is not still otherwise); meanwhile the firmware clock
   sync finds the servo period grid, on which every setpoint is scheduled;
4. each joint in turn: the plan of :mod:`gimbal_vbac.ident.excite`, setpoints written half a
   period before the period that takes them; every frame's rotation, split into the joint's
   angle and the rotation no joint made (a base moving on its own: refused);
5. back to the start pose; the fits (:mod:`gimbal_vbac.ident.fit`) and their checks.

Progress goes to ``progress(text)``: the joint, the phase, the time left.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import datetime
import logging
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np

from ..camera.frames import SourceError, read_frame
from ..camera.model import CameraModel
from ..clock import Clock
from ..config import Config
from ..control.wrist import Wrist
from ..link.clocksync import FirmwareClockSync
from ..link.ports import LinkError
from ..link.serial_link import SerialLink
from ..link.units import pulse_us_to_angle, servo_arrays
from ..vision.tracker import FeatureTracker, LockError
from .excite import TICKS_PER_US, ExcitationPlan, plan_joint
from .fit import LEAD_S, FitError, JointFit, JointRecord, fit_joint
from .measure import JointProjector
from .plant_file import JOINT_ROLES, PLANT_FILE_VERSION, PlantFile, ServoFit, ServosFit

__all__ = ["Identifier", "IdentifyError", "IdentifyResult", "CalibrationProblem",
           "MIN_FEATURES", "STILL_S", "STILL_LIMIT_DEG", "SCALE_TOLERANCE"]

log = logging.getLogger(__name__)

# Corners the tracker must hold for the rotation to be measured to ~0.01 deg (the homography
# of ~100 features at 0.04 px each; 20 is where its noise starts to show in the fits).
MIN_FEATURES = 20
TEXTURE_S = 0.4                 # frames the texture check looks at
STILL_S = 1.0                   # the stillness check, servos still
# The view may not turn by more than this while the servos hold (the tracker's noise is
# ~0.01 deg; a hand-held base turns by degrees in a second).
STILL_LIMIT_DEG = 0.1
# During a joint's excitation the rotation no joint made may not exceed this plus a fraction
# of the joint's angle (the parallax the depth estimate leaves, ~0.3 % here; 3 % is margin).
OFF_AXIS_LIMIT_DEG = 0.15
OFF_AXIS_FRACTION = 0.03
SCALE_TOLERANCE = 0.10          # |scale - 1| above this is a calibration error
STAIRS_RELATIVE_MAX = 0.08      # step-fit residual / step size above this: a poor fit
CHIRP_RELATIVE_MAX = 0.35       # chirp residual / chirp motion above this: a poor fit
SYNC_WAIT_S = 3.0               # longest wait for the firmware clock sync's period grid
TAIL_S = 0.25                   # frames recorded after a joint's last setpoint
START_MARGIN_PERIODS = 3        # a joint's first setpoint acts this many periods ahead
PINGS = 5                       # round trips timed for the transport delay


class IdentifyError(Exception):
    """A refusal: one line saying why (the scene, the base, the fit, the link)."""


@dataclass(frozen=True)
class CalibrationProblem:
    joint: int
    name: str
    key: str                        # the config key to fix, e.g. servos[0].direction
    message: str


@dataclass
class IdentifyResult:
    fits: list[JointFit]
    records: list[JointRecord]
    plant: PlantFile
    problems: list[CalibrationProblem]
    duration_s: float               # on the identification's clock (simulated time in the sim)
    still_rotation_deg: float
    n_features: int
    extra: dict = field(default_factory=dict)


class Identifier:
    """One identification run; see the module docstring. ``joints``: indices (0 yaw, 1 pitch,
    2 roll); ``amplitude_deg``: the excitation's half-range."""

    def __init__(self, cfg: Config, source: Any, link: SerialLink, clock: Clock, *,
                 camera: CameraModel, joints=(0, 1, 2), amplitude_deg: float = 3.0,
                 progress: Callable[[str], None] = lambda text: None,
                 config_path: str = "", frame_hook: Optional[Callable] = None):
        self.cfg = cfg
        self.source = source
        self.link = link
        self.clock = clock
        self.joints = tuple(joints)
        self.amplitude_deg = float(amplitude_deg)
        self.progress = progress
        self.config_path = config_path
        self.frame_hook = frame_hook       # (joint, frame, angle rad, off-axis rad): diagnostics
        self.tracker = FeatureTracker(camera, tuple(source.size), cfg.processing, cfg.detector,
                                      cfg.tracker)
        self.wrist = Wrist(cfg)
        self.cal = servo_arrays(cfg.servos)
        self.sync = FirmwareClockSync()
        self.arming = False            # the simulator holds virtual time meanwhile
        self._last_status_t: Optional[float] = None
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="grab")
        self._base_ticks: list[int] = [0, 0, 0]
        self._q_ref = np.radians(cfg.kinematics.home_deg)
        self._projector: Optional[JointProjector] = None
        self._t_end_all = math.inf
        self._period_s = 0.02
        self._transport_s = 0.0
        self.records: list[JointRecord] = []     # the raw records, once excited

    # ------------------------------------------------------------------ the run

    async def run(self) -> IdentifyResult:
        t_start = None
        try:
            try:
                self.source.start()
            except SourceError as exc:
                raise IdentifyError(f"camera: {exc}") from None
            await self._bring_up_link()
            t_start = self.clock.now()
            n_feat = await self._texture_check()
            still = await self._still_check()
            records = []
            plans = [plan_joint(self.amplitude_deg, self.cfg.servos[j].us_per_deg,
                                self._period_s) for j in self.joints]
            left = sum(p.duration_s(self._period_s) + TAIL_S for p in plans)
            for j, plan in zip(self.joints, plans):
                records.append(await self._excite(j, plan, left))
                left -= plan.duration_s(self._period_s) + TAIL_S
            duration = self.clock.now() - t_start
            self.records = records
        finally:
            await self._shutdown()
        self.progress("fitting")
        fits = []
        for rec in records:
            try:
                fits.append(fit_joint(rec))
            except FitError as exc:
                raise IdentifyError(f"{rec.name}: cannot fit the response: {exc}") from None
        self._check_fits(fits)
        problems = self._calibration_problems(fits)
        plant = self._plant_file(fits)
        return IdentifyResult(fits, records, plant, problems, duration, still, n_feat)

    # ------------------------------------------------------------------ link

    async def _bring_up_link(self) -> None:
        link = self.link
        self.arming = True
        try:
            await link.connect()
            status = await link.get_status()
            if status.failsafe:
                await link.clear_failsafe()
            await link.enable()
            # the transport delay: half the shortest of a few round trips (wall clock; the
            # link's own heartbeat statistics run on its clock, virtual in the simulator)
            self._transport_s = 0.5 * min([await link.ping(b"ident") for _ in range(PINGS)])
        except LinkError as exc:
            raise IdentifyError(f"servo link: {exc}") from None
        finally:
            self.arming = False
        pulses = np.asarray(status.pulses_us, float)
        self._q_ref = pulse_us_to_angle(pulses, self.cal)
        # the firmware's offsets that hold the servos where they are (ticks, before direction)
        self._base_ticks = [int(round(TICKS_PER_US * (p - s.center_pulse_us) * s.direction))
                            for p, s in zip(pulses, self.cfg.servos)]
        self._check_range()
        link.send_offsets(tuple(self._base_ticks))
        self._projector = JointProjector(self.wrist, self._q_ref, self.cfg.control.depth_m)
        self._period_s = (link.stats().frame_period_ms or 20) / 1000.0

    def _check_range(self) -> None:
        """The excitation must stay inside the joint limits and the pulse ranges."""
        a = self.amplitude_deg
        k = self.cfg.kinematics
        for j in self.joints:
            q = math.degrees(self._q_ref[j])
            s = self.cfg.servos[j]
            lo, hi = k.joint_lower_deg[j], k.joint_upper_deg[j]
            if q - a < lo or q + a > hi:
                raise IdentifyError(f"{JOINT_ROLES[j]} is at {q:.1f} deg: +-{a:g} deg about it "
                                    f"leaves the joint limits [{lo:g}, {hi:g}] "
                                    f"(kinematics.joint_*_deg[{j}]); move it first (home)")
            pulse = s.center_pulse_us + s.direction * (q - s.zero_offset_deg) * s.us_per_deg
            span = a * s.us_per_deg
            if pulse - span < s.min_pulse_us or pulse + span > s.max_pulse_us:
                raise IdentifyError(f"{JOINT_ROLES[j]}: +-{a:g} deg about the pulse "
                                    f"{pulse:.0f} us leaves servos[{j}].min_pulse_us / "
                                    f"max_pulse_us; move it first (home)")

    async def _shutdown(self) -> None:
        try:
            if self.link.connected:
                self.link.send_offsets(tuple(self._base_ticks))
                await asyncio.sleep(0)
        finally:
            await self.link.close()
            self.source.stop()
            self._executor.shutdown(wait=False)

    def _feed_sync(self) -> None:
        s = self.link.stats()
        if s.last_status is None or s.last_status_t_mono == self._last_status_t:
            return
        self._last_status_t = s.last_status_t_mono
        self.sync.add_status(s.last_status_t_sent, s.last_status_t_mono, s.last_status)

    # ------------------------------------------------------------------ frames

    async def _frame(self):
        """The next frame (None on a timeout); the link's statuses fed to the clock sync."""
        timeout = 10.0 / self.cfg.camera.fps
        try:
            frame = await read_frame(self.source, timeout, self._executor)
        except SourceError as exc:
            raise IdentifyError(f"camera: {exc}") from None
        self._feed_sync()
        if self.link.fatal_error is not None:
            raise IdentifyError(f"servo link: {self.link.fatal_error}")
        return frame

    async def _texture_check(self) -> int:
        self.progress("texture check")
        t_end = self.clock.now() + TEXTURE_S
        n = best = 0          # the last frame's corners decide; the most seen is reported
        while self.clock.now() < t_end:
            frame = await self._frame()
            if frame is not None:
                n = self.tracker.update(frame).n
                best = max(best, n)
        if n < MIN_FEATURES:
            n = best
            raise IdentifyError(f"too little texture: {n} corners tracked, need {MIN_FEATURES} "
                                f"(point the camera at a static, textured scene)")
        try:
            res = self.tracker.lock()
        except LockError as exc:
            raise IdentifyError(f"too little texture: {exc}") from None
        return res.n

    async def _still_check(self) -> float:
        """The view with the servos still; the largest rotation seen (deg). Waits for the
        firmware clock sync's grid meanwhile."""
        self.progress(f"stillness check ({STILL_S:g} s)")
        t_end = self.clock.now() + STILL_S
        worst = 0.0
        while self.clock.now() < t_end or self.sync.period_grid() is None:
            if self.clock.now() > t_end + SYNC_WAIT_S:
                raise IdentifyError("servo link: no firmware clock sync (STATUS replies) within "
                                    f"{SYNC_WAIT_S:g} s")
            frame = await self._frame()
            if frame is None:
                continue
            res = self.tracker.update(frame)
            self._require_view(res, "the stillness check")
            rv = self._projector.rotvec(res.H_cur_to_ref)
            worst = max(worst, math.degrees(float(np.linalg.norm(rv))))
            if worst > STILL_LIMIT_DEG:
                raise IdentifyError(f"the view moved on its own: {worst:.2f} deg while the "
                                    f"servos held still (the base is not still; put the gimbal "
                                    f"on a fixed support)")
        return worst

    def _require_view(self, res, where: str) -> None:
        if res.lost or res.H_cur_to_ref is None:
            raise IdentifyError(f"lost the view during {where}: {res.n_inliers} features "
                                f"(need {self.cfg.tracker.min_features}; too little texture, or "
                                f"the scene moved)")

    # ------------------------------------------------------------------ one joint

    async def _excite(self, j: int, plan: ExcitationPlan, left_s: float) -> JointRecord:
        name = JOINT_ROLES[j]
        writes: list[tuple[float, int, str, bool]] = []
        state = {"done": False}

        async def commander() -> None:
            # the grid's origin moves with each STATUS (it is the next period start then):
            # the plan is laid out from a fixed start time and snapped to the grid at each write
            t0, period = self.sync.period_grid()
            t_first = t0 + period * (math.ceil((self.clock.now() - t0) / period)
                                     + START_MARGIN_PERIODS)
            phase = None
            for sp in plan.setpoints:
                t0, period = self.sync.period_grid()
                t_act = t_first + sp.period * period
                t_act = t0 + period * round((t_act - t0) / period)
                wait = t_act - LEAD_S - 0.5 * period - self.clock.now()
                if wait > 0:
                    await self.clock.sleep(wait)
                if sp.phase != phase:
                    phase = sp.phase
                    self.progress(f"{name}: {phase} "
                                  f"({left_s - (t_act - self._t_joint0):.0f} s left)")
                ticks = list(self._base_ticks)
                ticks[j] += sp.ticks
                self.link.send_offsets(tuple(ticks))
                writes.append((self.clock.now(), sp.ticks, sp.phase, sp.reversal))
            # the last setpoint's hold
            await self.clock.sleep((plan.periods - plan.setpoints[-1].period) * period)
            state["done"] = True

        # a new reference per joint: the joint excited before comes back only to within its
        # play, which would count as rotation no joint of this one made
        try:
            self.tracker.relock()
        except LockError as exc:
            raise IdentifyError(f"too little texture before the {name} excitation: {exc}") \
                from None
        self._t_joint0 = self.clock.now()
        task = asyncio.get_running_loop().create_task(commander(), name=f"excite-{name}")
        frames: list[tuple[float, float, float, int]] = []
        t_done = None
        try:
            while True:
                if task.done() and task.exception() is not None:
                    raise task.exception()
                if state["done"] and t_done is None:
                    t_done = self.clock.now()
                if t_done is not None and self.clock.now() >= t_done + TAIL_S:
                    break
                frame = await self._frame()
                if frame is None:
                    continue
                res = self.tracker.update(frame)
                self._require_view(res, f"the {name} excitation")
                rv = self._projector.rotvec(res.H_cur_to_ref)
                along, off = self._projector.split(rv, j)
                limit = math.radians(OFF_AXIS_LIMIT_DEG) + OFF_AXIS_FRACTION * abs(along)
                if off > limit:
                    raise IdentifyError(f"the view moved on its own during the {name} "
                                        f"excitation: {math.degrees(off):.2f} deg that no joint "
                                        f"made (the base is not still)")
                frames.append((frame.t_capture_s, along, off, frame.index))
                if self.frame_hook is not None:
                    self.frame_hook(j, frame, along, off)
        finally:
            if not task.done():
                task.cancel()
        t, a, o, k = (np.array(c) for c in zip(*frames)) if frames else (np.zeros(0),) * 4
        s = self.cfg.servos[j]
        transport = self._transport_s
        w = list(zip(*writes))
        return JointRecord(j, name, math.radians(1.0 / (TICKS_PER_US * s.us_per_deg)),
                           self.sync.period_grid(), np.array(w[0]), np.array(w[1]), list(w[2]),
                           np.array(w[3]), t, a, o, transport, k.astype(int))

    # ------------------------------------------------------------------ checks and results

    def _check_fits(self, fits: list[JointFit]) -> None:
        for f in fits:
            if f.stairs_relative > STAIRS_RELATIVE_MAX:
                raise IdentifyError(f"{f.name}: poor fit: the step responses leave "
                                    f"{math.degrees(f.chosen.residual_rad):.3f} deg RMS "
                                    f"({100 * f.stairs_relative:.0f} % of a step; at most "
                                    f"{100 * STAIRS_RELATIVE_MAX:.0f} %): the servo does not "
                                    f"behave as a lagged servo, or the view is noisy")
            if math.isfinite(f.chirp_relative) and f.chirp_relative > CHIRP_RELATIVE_MAX:
                raise IdentifyError(f"{f.name}: poor fit: the model misses the chirp by "
                                    f"{math.degrees(f.chirp_residual_rad):.3f} deg RMS "
                                    f"({100 * f.chirp_relative:.0f} % of its motion; at most "
                                    f"{100 * CHIRP_RELATIVE_MAX:.0f} %)")

    def _calibration_problems(self, fits: list[JointFit]) -> list[CalibrationProblem]:
        out = []
        for f in fits:
            s = self.cfg.servos[f.joint]
            g = f.chosen.gain
            if g < 0:
                out.append(CalibrationProblem(
                    f.joint, f.name, f"servos[{f.joint}].direction",
                    f"{f.name} turns the wrong way: set servos[{f.joint}].direction to "
                    f"{-s.direction:+d} (now {s.direction:+d})"))
            scale = 1.0 / abs(g) if g != 0 else math.inf
            if abs(scale - 1.0) > SCALE_TOLERANCE:
                out.append(CalibrationProblem(
                    f.joint, f.name, f"servos[{f.joint}].us_per_deg",
                    f"{f.name} turns {abs(g):.3f} times the angle commanded: set "
                    f"servos[{f.joint}].us_per_deg to {s.us_per_deg * scale:.3g} "
                    f"(now {s.us_per_deg:g}; {100 * (scale - 1):+.0f} %)"))
        return out

    def _plant_file(self, fits: list[JointFit]) -> PlantFile:
        servos = {}
        for f in fits:
            c = f.chosen
            servos[f.name] = ServoFit(
                delay_s=c.delay_s, delay_se_s=c.se.get("delay_s", math.inf),
                response="second_order" if c.order == 2 else "first_order",
                lag_s=c.lag_s, lag_se_s=c.se.get("lag_s", math.inf),
                first_order_residual_deg=math.degrees(f.first.residual_rad),
                second_order_residual_deg=math.degrees(f.second.residual_rad),
                gain=c.gain, rate_min_deg_s=math.degrees(f.rate_seen_rad_s),
                backlash_deg=math.degrees(f.backlash_rad),
                natural_hz=c.natural_hz, natural_se_hz=c.se.get("natural_hz") if c.order == 2
                else None, damping=c.damping,
                rate_deg_s=None if f.rate_rad_s is None else math.degrees(f.rate_rad_s),
                deadband_us=f.deadband_us,
                chirp_residual_deg=math.degrees(f.chirp_residual_rad)
                if math.isfinite(f.chirp_residual_rad) else None)
        second = sum(f.chosen.order == 2 for f in fits) * 2 >= len(fits)
        fam = [f.second if second else f.first for f in fits]
        delays = np.array([f.chosen.delay_s for f in fits])
        delay_se = np.array([f.chosen.se.get("delay_s", 0.0) for f in fits])
        lags = np.array([r.lag_s for r in fam])
        lag_se = np.array([r.se.get("lag_s", 0.0) for r in fam])

        def uncertainty(values, se):
            mean_se = math.sqrt(float(np.sum(np.square(se)))) / len(values)
            return max(2.0 * mean_se, 0.5 * float(values.max() - values.min()))
        transport = self._transport_s
        period = self._period_s
        stamp = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
        return PlantFile(
            version=PLANT_FILE_VERSION, servo_period_s=period, transport_delay_s=transport,
            actuation_delay_s=transport + LEAD_S + 0.5 * period,
            camera_latency_s=float(delays.mean()),
            camera_latency_uncertainty_s=uncertainty(delays, delay_se),
            response="second_order" if second else "first_order",
            servo_lag_s=float(lags.mean()), servo_lag_uncertainty_s=uncertainty(lags, lag_se),
            servo_natural_hz=float(np.mean([r.natural_hz for r in fam])) if second else None,
            servo_damping=float(np.mean([r.damping for r in fam])) if second else None,
            identified_on=f"{stamp} with {self.config_path or 'the config given'}",
            servos=ServosFit(**servos))
