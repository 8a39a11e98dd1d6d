"""The closed-loop simulation: the unchanged Controller against the simulated gimbal.

:func:`simulate` builds the plant (virtual clock: :class:`~gimbal_vbac.sim.harness.VirtualSimSource`
with the firmware behind a real pty; or real time: :class:`~gimbal_vbac.sim.harness.RealtimeSimTarget`
and a rendering thread), runs :class:`~gimbal_vbac.service.controller.Controller` on it,
and returns the report (:mod:`gimbal_vbac.sim.report`) with the ground truth of the pointing
error after the first lock (:mod:`gimbal_vbac.sim.metrics`) and of the mode
(:mod:`gimbal_vbac.sim.scenario`).
"""

from __future__ import annotations

import asyncio
import math
import signal
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from ..camera.model import CalibrationError, CameraModel, load_calibration
from ..clock import MonotonicClock, VirtualClock
from ..config import Config, config_to_dict, replace_in
from ..control.kinematics import rotation_angle
from ..errors import UsageError
from ..link.serial_link import SerialLink
from ..service.controller import STATE_NAMES, Controller
from ..service.recorder import Recorder, write_run
from .harness import FaultPlan, RealtimeSimTarget, VirtualSimSource
from .metrics import PointingErrorLog
from .motion import ProfileError
from .report import build_report, guard_report, injected_report
from .scenario import ModeScenario
from .scene import SceneError
from .world import SimWorld

__all__ = ["SimResult", "simulate", "sim_config", "make_world"]


@dataclass
class SimResult:
    report: dict[str, Any]
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    error_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    states: list = field(default_factory=list)
    controller: Any = None
    wall_s: float = 0.0
    sim_s: float = 0.0            # simulated time actually run (< sim.duration_s if interrupted)
    interrupted: bool = False


def sim_config(cfg: Config, *, duration_s: float | None = None, scene: str | None = None,
               motion: str | None = None, seed: int | None = None, law: str | None = None,
               realtime: bool | None = None, mode: str | None = None) -> Config:
    """Apply the sim CLI overrides (already validated) to a config."""
    for key, value in (("sim.duration_s", None if duration_s is None else float(duration_s)),
                       ("sim.scene", scene), ("sim.profile", motion),
                       ("sim.seed", None if seed is None else int(seed)),
                       ("control.law", law),
                       ("sim.realtime", None if realtime is None else bool(realtime)),
                       ("control.mode", mode)):
        if value is not None:
            cfg = replace_in(cfg, key, value)
    return cfg


def make_world(cfg: Config) -> SimWorld:
    """The SimWorld of a config; bad scene, motion or calibration -> UsageError naming the
    argument or file."""
    try:
        return SimWorld(cfg)
    except CalibrationError as exc:      # the simulated camera renders through the file
        raise UsageError(str(exc)) from None
    except SceneError as exc:
        raise UsageError(f"--scene: {exc}") from None
    except ProfileError as exc:
        raise UsageError(f"--motion: {exc}") from None


def load_camera(cfg: Config) -> CameraModel:
    """The controller knows the camera only through its calibration file, as on the board
    (the simulated camera renders through the same file)."""
    try:
        return load_calibration(cfg.calibration.file)
    except CalibrationError as exc:
        raise UsageError(str(exc)) from None


class _VirtualPlant:
    """Virtual clock: the harness moves time from event to event (deterministic for a seed)."""

    def __init__(self, world: SimWorld, cfg: Config, faults: Optional[FaultPlan],
                 q_start_rad: Optional[np.ndarray]):
        self.clock = VirtualClock()
        self.source = VirtualSimSource(world, cfg, self.clock,
                                       processing_s=cfg.sim.processing_ms / 1e3, faults=faults)
        self.link = SerialLink(replace_in(cfg, "serial.port", self.source.pty.path).serial,
                               cfg.servos, clock=self.clock)
        self.source.link = self.link
        if q_start_rad is not None:
            self.source.place_gimbal(q_start_rad)

    def exposure_q(self, t_exp: float) -> np.ndarray:
        return self.source.servos.q_at(t_exp)

    def to_sim(self, t: float) -> float:
        return t

    def bind(self, controller: Controller) -> None:
        # The harness holds virtual time still while the link is mid-exchange (handshake,
        # re-arm), so the outcome does not depend on how fast the machine is.
        self.source.hold_time = lambda: controller.link_arming

    def stop(self) -> None:
        pass


class _RealtimePlant:
    """Wall clock: the firmware and servo physics in a thread, the camera renders in another."""

    def __init__(self, world: SimWorld, cfg: Config):
        self.clock = MonotonicClock()
        self.target = RealtimeSimTarget(world)
        t0 = time.monotonic()
        self.source = world.make_realtime_camera(self.target.q_at)
        self.link = SerialLink(replace_in(cfg, "serial.port", self.target.path).serial, cfg.servos,
                               clock=self.clock)
        self.target.start(t0)
        self._to_sim = self.source.sim_time if hasattr(self.source, "sim_time") else (lambda t: t - t0)

    def exposure_q(self, t_exp: float) -> np.ndarray:
        return self.target.q_at(t_exp)

    def to_sim(self, t: float) -> float:
        return self._to_sim(t)

    def bind(self, controller: Controller) -> None:
        pass

    def stop(self) -> None:
        self.target.stop()


def _check_scenario(cfg: Config, initial_offset_deg, slew_yaw_deg) -> None:
    mode = cfg.control.mode
    if slew_yaw_deg is not None and mode != "slew":
        raise UsageError(f"--slew-yaw-deg: needs --mode slew (mode is {mode!r})")
    if (initial_offset_deg or slew_yaw_deg) and cfg.sim.realtime:
        raise UsageError("--initial-offset-deg/--slew-yaw-deg: not with --realtime")


async def simulate(cfg: Config, *, faults: Optional[FaultPlan] = None,
                   record_dir: str | None = None, config_path: str | None = None,
                   world: Optional[SimWorld] = None, server=None,
                   initial_offset_deg: float | None = None, slew_yaw_deg: float | None = None,
                   recorder: Optional[Recorder] = None,
                   error_log: Optional[PointingErrorLog] = None,
                   injected: Optional[list] = None, progress=None) -> SimResult:
    """Run the closed loop on the virtual clock (or the wall clock with sim.realtime).

    cfg.control.mode picks the mode (docs/modes.md). initial_offset_deg: the gimbal starts
    that far off the reference pose (home) in yaw; the reference is the view at home (DCT
    servos to it; every mode reports final_error_deg to it). slew_yaw_deg (slew mode): save
    the start view after the first lock, point the joints away by that yaw, slew back.
    server(controller): an async context manager run around the controller (the control
    socket of --tui, test scripts). recorder / error_log: replacements for the per-frame
    recorder and the ground-truth log (bench_memory). injected: [(kind, t_s, dur_s)] of
    ``sim --inject`` (in ``faults``), reported one by one. Saved views go to a temporary
    directory.
    progress: a text stream for a progress line (the CLI gives stderr on a TTY for long
    virtual-clock runs), or None. A run stopped early (SIGINT, SIGTERM, a stop command)
    reports the simulated time it actually ran (``duration_s``), ``requested_duration_s``
    and ``interrupted: true``.
    """
    _check_scenario(cfg, initial_offset_deg, slew_yaw_deg)
    views_dir = tempfile.TemporaryDirectory(prefix="gimbal-vbac-views-")
    try:
        cfg = replace_in(cfg, "modes.views.directory", views_dir.name)
        world = world or make_world(cfg)
        camera = load_camera(cfg)
        q_home = np.radians(cfg.kinematics.home_deg)
        if cfg.sim.realtime:
            plant: Any = _RealtimePlant(world, cfg)
        else:
            q_start = q_home + np.radians([initial_offset_deg, 0.0, 0.0]) if initial_offset_deg else None
            plant = _VirtualPlant(world, cfg, faults, q_start)
        truth = error_log if error_log is not None else PointingErrorLog()
        recorder = recorder if recorder is not None else Recorder(state_names=STATE_NAMES)
        scenario = ModeScenario(world, cfg, initial_offset_deg=initial_offset_deg,
                                slew_yaw_deg=slew_yaw_deg)
        joints: list[tuple[float, np.ndarray]] = []        # true joints at each exposure
        controller = Controller(cfg, plant.source, plant.link, plant.clock, camera=camera,
                                recorder=recorder, config_path=config_path,
                                frame_hook=_ground_truth_hook(world, plant, truth, scenario, cfg,
                                                              joints))
        scenario.attach(controller)
        if cfg.control.mode == "dct" and initial_offset_deg:
            # the reference: the view at the reference pose (on the board: the frame on entering)
            controller.modes.dct_reference = world.render(0.0, q_home, index=0)
        plant.bind(controller)
        run = await _run(controller, cfg, plant, server, progress)
        wall = run.wall_s
        report = _report(cfg, world, plant, controller, truth, scenario, run, injected, joints)
    finally:
        views_dir.cleanup()
    if cfg.sim.realtime:
        report["wall_s"] = round(wall, 3)
    if record_dir:
        write_run(record_dir, recorder, {"config": config_to_dict(cfg), "report": report})
    err = truth.errors()
    states = [(t, st) for t, st, _ in controller.state_log]
    return SimResult(report, err["t_s"], err["error_deg"], states, controller, wall,
                     sim_s=run.sim_s, interrupted=bool(report["interrupted"]))


def _report(cfg: Config, world: SimWorld, plant, controller: Controller, truth: PointingErrorLog,
            scenario: ModeScenario, run, injected: Optional[list], joints: list) -> dict:
    """The sim report of a finished run: the ground truth, the controller's counters, the
    mode's figures, the guard, the plant, the injected faults and the loop estimate."""
    stats = run.stats
    report = build_report(cfg, truth_summary=_truth_summary(world, truth), t_first_lock_s=truth.t_ref_s,
                          stats=stats, frames_dropped_source=plant.source.stats.dropped,
                          setpoints_sent=plant.link.stats().setpoints_sent,
                          final_state=controller.state.value, sim_s=run.sim_s,
                          stopped_by=run.stopped_by)
    report.update(scenario.report())
    report.update(guard_report(controller.core.law_impl))
    report["frames_stale"] = stats.frames_stale
    report["camera_freezes"] = stats.camera_freezes
    report["firmware_failsafes"] = stats.firmware_failsafes
    report["recover_timeouts"] = stats.recover_timeouts
    report["plant"] = world.plant.to_dict()
    if injected:
        err = truth.errors()
        t_q = np.array([t for t, _ in joints])
        q = np.array([q for _, q in joints]) if joints else np.zeros((0, 3))
        report["injected"] = injected_report(injected, controller.state_log,
                                             controller.events, err["t_s"],
                                             err["error_deg"], t_q, q, cfg.sim.duration_s)
    # the law's online estimate of the loop timing, and the plant file it is compared with
    report["loop_estimate"] = controller.loop_estimate_report()
    return report


def _ground_truth_hook(world: SimWorld, plant, truth: PointingErrorLog, scenario: ModeScenario,
                       cfg: Config, joints: list):
    """The controller's frame_hook: the true camera orientation at each frame's exposure,
    into the pointing-error log (from the first lock) and the mode scenario."""
    dct = cfg.control.mode == "dct"

    def hook(frame, res, rec) -> None:
        controller = scenario.controller
        t_exp = frame.index / world.fps          # frame k is exposed at k / fps (sim time)
        q = plant.exposure_q(t_exp)
        joints.append((t_exp, q))
        R_wc = world.camera_rotation(t_exp, q)
        if truth.R_ref is None and dct and controller.modes.dct_active:
            # the reference image is the view at home at t = 0 (world frame: the base moves)
            truth.set_reference(scenario.R_ref0, t_exp)
        if truth.R_ref is None and controller.stats.locks > 0:
            truth.set_reference(R_wc, t_exp)
        if truth.R_ref is not None:
            truth.append(t_exp, R_wc)
            rec["true_error_deg"] = math.degrees(rotation_angle(R_wc @ truth.R_ref.T))
        scenario.on_frame(t_exp, q, R_wc)
    return hook


def _truth_summary(world: SimWorld, truth: PointingErrorLog) -> dict:
    step_starts = [w[0] for w in getattr(world.profile, "step_windows", ()) or ()]
    return truth.summary(step_starts_s=[s for s in step_starts
                                        if truth.t_ref_s is None or s >= truth.t_ref_s])


# A run counts as complete when it reached its duration to within this (one frame at 45 fps
# is 22 ms; the loop checks the duration between frames).
_COMPLETE_TOLERANCE_S = 0.05
# The progress line: shown for virtual-clock runs longer than this, refreshed this often (wall).
PROGRESS_MIN_DURATION_S = 10.0
PROGRESS_PERIOD_S = 0.5


@dataclass
class _RunOutcome:
    stats: Any
    wall_s: float
    sim_s: float
    stopped_by: Optional[str]      # "SIGINT", "SIGTERM", "stop command", or None (ran to the end)


def progress_text(sim_s: float, duration_s: float, wall_s: float) -> str:
    """The progress line: simulated / requested seconds, percent, speed against the wall."""
    speed = f"{sim_s / wall_s:.1f}x real time" if wall_s > 0 else "—"
    pct = 100.0 * sim_s / duration_s if duration_s > 0 else 0.0
    return f"sim {sim_s:7.1f} / {duration_s:g} s  {pct:3.0f}%  {speed}"


async def _show_progress(stream, clock, t0: float, duration_s: float, wall0: float) -> None:
    """Rewrite one line (``\r``) of ``stream`` every PROGRESS_PERIOD_S of wall time."""
    while True:
        await asyncio.sleep(PROGRESS_PERIOD_S)
        stream.write("\r" + progress_text(clock.now() - t0, duration_s,
                                           time.perf_counter() - wall0) + "\x1b[K")
        stream.flush()


async def _run(controller: Controller, cfg: Config, plant, server, progress=None) -> _RunOutcome:
    """Run the controller for sim.duration_s; SIGINT/SIGTERM stop it early (and are reported)."""
    signalled: list[str] = []
    loop = asyncio.get_running_loop()

    def on_signal(sig: signal.Signals) -> None:
        signalled.append(sig.name)
        controller.request_stop()

    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, on_signal, sig)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):   # not the main thread
            pass
    wall0 = time.perf_counter()
    t0 = controller.clock.now()
    ticker = None
    if progress is not None:
        ticker = loop.create_task(_show_progress(progress, controller.clock, t0,
                                                 cfg.sim.duration_s, wall0))
    srv_ctx = server(controller) if server is not None else None
    mav = None
    if cfg.mavlink.endpoint:
        from ..service.mavlink import MavlinkEndpoint      # pymavlink only when asked for
        mav = MavlinkEndpoint(controller, cfg)
        await mav.start()
    if srv_ctx is not None:
        await srv_ctx.__aenter__()
    try:
        stats = await controller.run(duration_s=cfg.sim.duration_s)
    finally:
        if ticker is not None:
            ticker.cancel()
            progress.write("\r\x1b[K")
            progress.flush()
        if srv_ctx is not None:
            await srv_ctx.__aexit__(None, None, None)
        if mav is not None:
            await mav.close()
        plant.stop()
        for sig in installed:
            loop.remove_signal_handler(sig)
    sim_s = controller.clock.now() - t0
    stopped_by = signalled[0] if signalled else None
    if stopped_by is None and sim_s < cfg.sim.duration_s - _COMPLETE_TOLERANCE_S:
        stopped_by = "stop command" if controller.stopping else "source finished"
    return _RunOutcome(stats, time.perf_counter() - wall0, sim_s, stopped_by)
