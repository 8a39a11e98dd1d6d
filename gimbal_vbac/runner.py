"""`gimbal-vbac run` (the board) and `gimbal-vbac sim` (the closed-loop simulation).

Both build the same :class:`~gimbal_vbac.app.Controller`; they differ only in the frame
source, the serial port behind the link, and the clock. ``sim`` prints a short human summary
and, with ``--report``, writes the JSON report of issue 5 (ground-truth pointing error after
the first lock, loop rate, latency, faults).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .camera_model import CalibrationError, load_calibration
from .cliargs import degrees, positive_float
from .clock import MonotonicClock, VirtualClock
from .config import (DEFAULT_CONFIG, SIM_CONFIG, Config, ConfigError, config_to_dict,
                     load_config, replace_in)
from .link import LinkError, SerialLink
from .recorder import Recorder, atomic_write_text, write_run

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2
PROFILES = ("still", "steps", "sine", "handheld")
MODES = ("hold", "centre", "slew", "dct")
# --slew-yaw-deg: the start view is saved this long after the first lock, and the slew back
# starts this long after the pointing-away move ended (servos settled).
SLEW_SAVE_AFTER_LOCK_S = 0.3
SLEW_START_AFTER_MOVE_S = 0.3


class UsageError(Exception):
    """Bad CLI input: one line, exit 2."""


# ------------------------------------------------------------------------------ helpers

def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if not 0 <= v < 2**32:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, 2^32), got {text!r}")
    return v


def _load(path: str) -> Config:
    try:
        return load_config(path)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None


def _signals(loop: asyncio.AbstractEventLoop, controller) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, controller.request_stop)
        except (NotImplementedError, RuntimeError):   # not the main thread (tests)
            pass


# ------------------------------------------------------------------------------ sim

@dataclass
class SimResult:
    report: dict[str, Any]
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    error_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    states: list = field(default_factory=list)
    controller: Any = None


def sim_config(cfg: Config, *, duration_s: float | None = None, scene: str | None = None,
               motion: str | None = None, seed: int | None = None, law: str | None = None,
               realtime: bool | None = None, mode: str | None = None) -> Config:
    """Apply the sim CLI overrides (already validated) to a config."""
    if duration_s is not None:
        cfg = replace_in(cfg, "sim.duration_s", float(duration_s))
    if scene is not None:
        cfg = replace_in(cfg, "sim.scene", scene)
    if motion is not None:
        cfg = replace_in(cfg, "sim.profile", motion)
    if seed is not None:
        cfg = replace_in(cfg, "sim.seed", int(seed))
    if law is not None:
        cfg = replace_in(cfg, "control.law", law)
    if realtime is not None:
        cfg = replace_in(cfg, "sim.realtime", bool(realtime))
    if mode is not None:
        cfg = replace_in(cfg, "control.mode", mode)
    return cfg


def _ray_to_walls(o: np.ndarray, d: np.ndarray, D: float) -> np.ndarray:
    """First intersection of rays o + t d (d: (N, 3)) with the scene cube |x|_inf = D."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (D - o) / d, np.where(d < 0, (-D - o) / d, np.inf))
    return o + d * t.min(1, keepdims=True)


def _start_offset(source, cfg: Config, q0: np.ndarray) -> None:
    """Start the simulated servos and firmware at joint angles q0 (rad) instead of home."""
    from .servo_map import angle_to_pulse_us, servo_arrays
    from .sim.servos import ServoModel
    source.servos = ServoModel(cfg, 0.0, q0)
    pulse_us, _ = angle_to_pulse_us(q0, servo_arrays(cfg.servos))
    ticks = [int(round(2.0 * float(p))) for p in pulse_us]       # 0.5 us ticks
    source.fw._pulses = list(ticks)
    source.fw._targets = list(ticks)


def make_world(cfg: Config):
    """The SimWorld of a config; bad scene or motion -> UsageError naming the argument."""
    from .sim import SimWorld
    from .sim.motion import ProfileError
    from .sim.scene import SceneError
    try:
        return SimWorld(cfg)
    except SceneError as exc:
        raise UsageError(f"--scene: {exc}") from None
    except ProfileError as exc:
        raise UsageError(f"--motion: {exc}") from None


async def simulate(cfg: Config, *, faults=None, record_dir: str | None = None,
                   config_path: str | None = None, world=None, server=None,
                   initial_offset_deg: float | None = None,
                   slew_yaw_deg: float | None = None) -> SimResult:
    """Run the closed loop on the virtual clock (or the wall clock with sim.realtime).

    cfg.control.mode picks the mode (docs/modes.md). initial_offset_deg: the gimbal starts
    that far off the reference pose (home) in yaw; the reference is the view at home (DCT
    servos to it; every mode reports final_error_deg to it). slew_yaw_deg (slew mode): save
    the start view after the first lock, point the joints away by that yaw, slew back.
    Saved views go to a temporary directory.
    """
    import tempfile
    from .kinematics import rotation_angle
    from .modes import centre_report, dct_report, slew_report
    mode = cfg.control.mode
    if slew_yaw_deg is not None and mode != "slew":
        raise UsageError(f"--slew-yaw-deg: needs --mode slew (mode is {mode!r})")
    if (initial_offset_deg or slew_yaw_deg) and cfg.sim.realtime:
        raise UsageError("--initial-offset-deg/--slew-yaw-deg: not with --realtime")
    views_dir = tempfile.TemporaryDirectory(prefix="gimbal-vbac-views-")
    cfg = replace_in(cfg, "modes.views.directory", views_dir.name)
    from .app import STATE_NAMES, Controller
    from .sim.harness import RealtimeSimTarget, VirtualSimSource
    from .sim.metrics import PointingErrorLog

    world = world or make_world(cfg)
    # The controller knows the camera only through its calibration file, as on the board
    # (the simulated camera renders through the same file).
    try:
        camera = load_calibration(cfg.calibration.file)
    except CalibrationError as exc:
        raise UsageError(str(exc)) from None
    truth = PointingErrorLog()
    recorder = Recorder(state_names=STATE_NAMES)

    if cfg.sim.realtime:
        clock = MonotonicClock()
        target = RealtimeSimTarget(world)
        t0 = time.monotonic()
        source = world.make_realtime_camera(target.q_at)
        port = target.path
        link = SerialLink(replace_in(cfg, "serial.port", port).serial, cfg.servos, clock=clock)

        def exposure_q(t_exp):
            return target.q_at(t_exp)
        target.start(t0)
        to_sim = source.sim_time if hasattr(source, "sim_time") else (lambda t: t - t0)
    else:
        clock = VirtualClock()
        source = VirtualSimSource(world, cfg, clock, processing_s=cfg.sim.processing_ms / 1e3,
                                  faults=faults)
        target = None
        link = SerialLink(replace_in(cfg, "serial.port", source.pty.path).serial, cfg.servos,
                          clock=clock)
        source.link = link
        q_home = np.radians(cfg.kinematics.home_deg)
        if initial_offset_deg:
            _start_offset(source, cfg, q_home + np.radians([initial_offset_deg, 0.0, 0.0]))
        exposure_q = lambda t: source.servos.q_at(t)  # noqa: E731  (servos may be replaced)
        to_sim = lambda t: t  # noqa: E731

    controller = None
    q_home = np.radians(cfg.kinematics.home_deg)
    # mode ground truth
    mt: dict[str, Any] = dict(ref_err=[], dct_err=[], slew_t=[], slew_R=[], centre_px=[],
                              R_goal=None, t_slew=None, X_target=None, stage="wait_lock",
                              t_stage=None, t_target=None)

    def mode_hook(t_exp, q, R_wc):
        c = controller
        if initial_offset_deg is not None or mode == "dct":
            R_ref = world.camera_rotation(t_exp, q_home)
            e = math.degrees(rotation_angle(R_ref.T @ R_wc))
            mt["ref_err"].append(e)
            if mode == "dct" and c.modes.dct_active:
                mt["dct_err"].append(e)
        if mode == "centre" and c.modes.selector.acquired:
            if mt["X_target"] is None:
                wMc = world.camera_pose(t_exp, q)
                p = c.modes.selector.last_point_norm
                d = np.array([[p[0], p[1], 1.0]]) @ wMc[:3, :3].T
                mt["X_target"] = _ray_to_walls(wMc[:3, 3], d, world.scene.half_size_m)
                mt["t_target"] = t_exp
                mt["point_px"] = camera_c.project(c.modes.controller("centre").point.reshape(1, 2))[0]
            px, vis = world.project_points(mt["X_target"], t_exp, q)
            mt["centre_px"].append((t_exp, float(np.hypot(*(px[0] - mt["point_px"])))
                                    if vis[0] else math.nan))
        if mode == "slew" and slew_yaw_deg is not None:
            st = mt["stage"]
            if st == "wait_lock" and c.state.value == "HOLD":
                mt["stage"], mt["t_stage"] = "locked", t_exp
            elif st == "locked" and t_exp - mt["t_stage"] >= SLEW_SAVE_AFTER_LOCK_S:
                c.modes.save_view("start")
                mt["R_goal"] = R_wc
                c.move_joints(c.core.q_cmd + np.radians([slew_yaw_deg, 0.0, 0.0]))
                mt["stage"] = "moving"
            elif st == "moving" and c.state.value == "IDLE":
                mt["stage"], mt["t_stage"] = "moved", t_exp
            elif st == "moved" and t_exp - mt["t_stage"] >= SLEW_START_AFTER_MOVE_S:
                c.modes.goto_view("start")
                mt["stage"], mt["t_slew"] = "slewing", t_exp
            if mt["t_slew"] is not None:
                mt["slew_t"].append(t_exp)
                mt["slew_R"].append(R_wc)

    def frame_hook(frame, res, rec):
        t_exp = to_sim(frame.t_capture_s) - world.latency_s
        q = exposure_q(t_exp)
        R_wc = world.camera_rotation(t_exp, q)
        if truth.R_ref is None and mode == "dct" and controller.modes.dct_active:
            truth.set_reference(world.camera_rotation(t_exp, q_home), t_exp)
        if truth.R_ref is None and controller.stats.locks > 0:
            truth.set_reference(R_wc, t_exp)
        if truth.R_ref is not None:
            truth.append(t_exp, R_wc)
            rec["true_error_deg"] = math.degrees(rotation_angle(R_wc @ truth.R_ref.T))
        mode_hook(t_exp, q, R_wc)

    controller = Controller(cfg, source, link, clock, camera=camera, recorder=recorder,
                            frame_hook=frame_hook, config_path=config_path)
    camera_c = controller.camera_capture
    if mode == "dct" and initial_offset_deg:
        # the reference: the view at the reference pose (on the board: the frame on entering)
        controller.modes.dct_reference = world.render(0.0, q_home, index=0)
    if not cfg.sim.realtime:
        source.hold_time = lambda: controller.link_arming
    _signals(asyncio.get_running_loop(), controller)
    wall0 = time.perf_counter()
    srv_ctx = None
    if server is not None:
        srv_ctx = server(controller)
        await srv_ctx.__aenter__()
    try:
        stats = await controller.run(duration_s=cfg.sim.duration_s)
    finally:
        if srv_ctx is not None:
            await srv_ctx.__aexit__(None, None, None)
        if target is not None:
            target.stop()
    wall = time.perf_counter() - wall0

    step_starts = [w[0] for w in getattr(world.profile, "step_windows", ()) or ()]
    summary = truth.summary(step_starts_s=[s for s in step_starts if truth.t_ref_s is None
                                           or s >= truth.t_ref_s])
    lat = np.asarray(stats.latencies_ms, float)
    link_stats = link.stats()
    report = {
        "profile": cfg.sim.profile if not cfg.sim.profile.endswith(".csv") else Path(cfg.sim.profile).name,
        "seed": cfg.sim.seed, "law": cfg.control.law, "duration_s": cfg.sim.duration_s,
        "realtime": cfg.sim.realtime,
        "rms_error_deg": summary["rms_error_deg"], "p95_error_deg": summary["p95_error_deg"],
        "max_error_deg": summary["max_error_deg"],
        "optical_axis_rms_deg": summary["optical_axis_rms_deg"],
        "roll_rms_deg": summary["roll_rms_deg"], "settle_time_s": summary["settle_time_s"],
        "settle_times_s": summary["settle_times_s"], "steps_unsettled": summary["steps_unsettled"],
        "t_first_lock_s": truth.t_ref_s,
        "loop_hz": round(stats.loop_hz(), 3), "frames": stats.frames,
        "frames_dropped": stats.frames_dropped + source.stats.dropped,
        "reacquisitions": stats.reacquisitions, "faults": stats.faults,
        "camera_faults": stats.camera_faults, "link_faults": stats.link_faults,
        "latency_ms_mean": float(lat.mean()) if lat.size else None,
        "latency_ms_p95": float(np.percentile(lat, 95)) if lat.size else None,
        "setpoints_sent": link_stats.setpoints_sent,
        "final_state": controller.state.value,
        "mode": mode,
    }
    if initial_offset_deg is not None:
        report["initial_offset_deg"] = float(initial_offset_deg)
        report["final_error_deg"] = mt["ref_err"][-1] if mt["ref_err"] else None
    if mode == "dct":
        report.update(dct_report(mt["dct_err"], tolerance_deg=0.2))
        report["dct_converged"] = bool(controller.modes.controller("dct").converged)
    elif mode == "slew":
        ctl = controller.modes.controller("slew")
        if mt["t_slew"] is not None:
            report.update(slew_report(mt["slew_t"], mt["slew_R"], mt["R_goal"], mt["t_slew"],
                                      ctl.planned_time_s, tolerance_deg=0.1))
            report["slew_phase"] = ctl.phase
            report["slew_reason"] = ctl.reason
        else:
            report.update({"slew_time_s": None, "planned_time_s": None, "final_error_deg": None,
                           "overshoot_deg": None, "slew_phase": ctl.phase,
                           "slew_reason": "no slew (--slew-yaw-deg not given, or no lock)"})
    elif mode == "centre":
        t0 = mt["t_target"]
        errs = [e for t, e in mt["centre_px"] if t0 is not None and t - t0 >= 0.5]
        report.update(centre_report(errs))
    views_dir.cleanup()
    if cfg.sim.realtime:
        report["wall_s"] = round(wall, 3)
    if record_dir:
        write_run(record_dir, recorder, {"config": config_to_dict(cfg), "report": report})
    err = truth.errors()
    states = [(t, st) for t, st, _ in controller.state_log]
    res = SimResult(report, err["t_s"], err["error_deg"], states, controller)
    res.wall_s = wall
    return res


def _summary_text(r: dict, wall_s: float) -> str:
    def f(x, fmt="{:.3f}"):
        return "n/a" if x is None else fmt.format(x)
    speed = r["duration_s"] / wall_s if wall_s > 0 else float("nan")
    return "\n".join([
        f"simulated {r['duration_s']:g} s of '{r['profile']}' (seed {r['seed']}, law {r['law']}) "
        f"in {wall_s:.1f} s wall ({speed:.1f}x real time)",
        f"pointing error after lock: RMS {f(r['rms_error_deg'])} deg, p95 {f(r['p95_error_deg'])}"
        f" deg, max {f(r['max_error_deg'])} deg (optical axis RMS {f(r['optical_axis_rms_deg'])},"
        f" roll RMS {f(r['roll_rms_deg'])})",
        f"loop {r['loop_hz']:.1f} Hz, {r['frames']} frames, {r['frames_dropped']} dropped, "
        f"latency mean {f(r['latency_ms_mean'], '{:.1f}')} ms, "
        f"{r['reacquisitions']} re-acquisitions, {r['faults']} faults, final state {r['final_state']}",
        *_mode_summary(r),
    ])


def _mode_summary(r: dict) -> list[str]:
    keys = {"slew": ("slew_time_s", "planned_time_s", "final_error_deg", "overshoot_deg",
                     "slew_phase"),
            "dct": ("final_error_deg", "iterations", "dct_converged"),
            "centre": ("centre_error_px_rms",)}.get(r.get("mode"), ())
    if "initial_offset_deg" in r and "final_error_deg" not in keys:
        keys = keys + ("final_error_deg",)
    if not keys:
        return []
    cells = [f"{k} {r.get(k):.4g}" if isinstance(r.get(k), float) else f"{k} {r.get(k)}"
             for k in keys]
    return [f"mode {r['mode']}: " + ", ".join(cells)]


def cmd_sim(args: argparse.Namespace) -> int:
    from .logsetup import setup_logging
    cfg = _load(args.config)
    setup_logging("WARNING" if args.quiet else cfg.logging.level)
    if args.motion is not None and args.motion not in PROFILES:
        if not args.motion.lower().endswith(".csv"):
            raise UsageError(f"--motion: expected one of {', '.join(PROFILES)} or a .csv file, "
                             f"got {args.motion!r}")
        if not Path(args.motion).is_file():
            raise UsageError(f"--motion: file not found: {args.motion!r}")
    if args.scene is not None and not Path(args.scene).is_file():
        raise UsageError(f"--scene: file not found: {args.scene!r}")
    if args.tui and not args.realtime:
        raise UsageError("--tui: needs --realtime (the UI follows the wall clock)")
    cfg = sim_config(cfg, duration_s=args.duration, scene=args.scene,
                     motion=None if args.motion is None else (args.motion if args.motion in PROFILES
                                                              else str(Path(args.motion).resolve())),
                     seed=args.seed, law=args.law, realtime=True if args.realtime else None,
                     mode=args.mode)
    mode = cfg.control.mode
    if args.slew_yaw_deg is not None:
        if mode != "slew":
            raise UsageError(f"--slew-yaw-deg: needs --mode slew (mode is {mode!r})")
        if not (math.isfinite(args.slew_yaw_deg) and 0 < abs(args.slew_yaw_deg) <= 90):
            raise UsageError(f"--slew-yaw-deg: expected a yaw in [-90, 90] deg other than 0, "
                             f"got {args.slew_yaw_deg:g}")
    if args.initial_offset_deg is not None and not (
            math.isfinite(args.initial_offset_deg) and abs(args.initial_offset_deg) <= 30):
        raise UsageError(f"--initial-offset-deg: expected an offset in [-30, 30] deg, "
                         f"got {args.initial_offset_deg:g}")
    if (args.slew_yaw_deg is not None or args.initial_offset_deg is not None) and args.realtime:
        raise UsageError("--slew-yaw-deg/--initial-offset-deg: not with --realtime")
    world = make_world(cfg)
    if args.report:
        rp = Path(args.report)
        if not rp.parent.is_dir():
            raise UsageError(f"--report: directory does not exist: {str(rp.parent)!r}")
    server = None
    if args.tui:
        server = _tui_server(cfg, args.config)
    res = asyncio.run(simulate(cfg, record_dir=args.record, config_path=args.config, world=world,
                               server=server, initial_offset_deg=args.initial_offset_deg,
                               slew_yaw_deg=args.slew_yaw_deg))
    print(_summary_text(res.report, res.wall_s))
    if args.report:
        atomic_write_text(args.report, json.dumps(res.report, indent=2) + "\n")
        print(f"report written to {args.report}")
    return EXIT_OK


def _tui_server(cfg: Config, config_path: str):
    """Control socket for `--tui`: the UI runs in its own process (timing isolation)."""
    import subprocess
    import tempfile
    from contextlib import asynccontextmanager
    from .control_socket import ControlServer

    sock = os.path.join(tempfile.mkdtemp(prefix="gimbal-vbac-"), "control.sock")
    tcfg = replace_in(cfg, "telemetry.socket_path", sock).telemetry

    @asynccontextmanager
    async def serve(controller):
        async with ControlServer(controller, tcfg, config_path=config_path):
            proc = subprocess.Popen([sys.executable, "-m", "gimbal_vbac", "tui", "--socket", sock,
                                     "--config", config_path])
            try:
                yield
            finally:
                if proc.poll() is None:
                    proc.terminate()
                    try:
                        proc.wait(2.0)
                    except subprocess.TimeoutExpired:
                        proc.kill()

    return serve


# ------------------------------------------------------------------------------ run (board)

async def run_board(cfg: Config, config_path: str, *, with_socket: bool = True,
                    with_tui: bool = False) -> int:
    from .app import Controller
    from .control_socket import ControlServer, ControlSocketError
    from .sdnotify import Notifier
    from .sources import make_source

    try:
        camera = load_calibration(cfg.calibration.file)
    except CalibrationError as exc:
        raise UsageError(str(exc)) from None
    source = make_source(cfg)
    clock = MonotonicClock()
    link = SerialLink(cfg.serial, cfg.servos, clock=clock)
    notifier = Notifier(unset_environment=True)
    controller = Controller(cfg, source, link, clock, camera=camera, notifier=notifier,
                            config_path=config_path)
    _signals(asyncio.get_running_loop(), controller)
    server = ControlServer(controller, cfg.telemetry, config_path=config_path) if with_socket else None
    ui = None
    try:
        if server is not None:
            try:
                await server.start()
            except ControlSocketError as exc:
                log.error("%s", exc)
                return EXIT_FAILURE
        if with_tui:
            import subprocess
            ui = subprocess.Popen([sys.executable, "-m", "gimbal_vbac", "tui", "--socket",
                                   cfg.telemetry.socket_path, "--config", config_path])
        await controller.run()
    except LinkError as exc:
        log.error("%s", exc)
        return EXIT_FAILURE
    finally:
        if ui is not None and ui.poll() is None:
            ui.terminate()
        if server is not None:
            await server.close()
    return EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    import faulthandler
    from .logsetup import setup_logging
    cfg = _load(args.config)
    setup_logging(cfg.logging.level)
    faulthandler.enable()      # a watchdog SIGABRT dumps the stacks to the journal
    if cfg.camera.source == "sim":
        raise UsageError(f"{args.config}: camera.source: 'sim' is for `gimbal-vbac sim`; "
                         f"`run` drives real hardware (v4l2 or replay)")
    if cfg.serial.port.startswith("sim://"):
        log.warning("serial.port is sim://: commanding the in-process simulated firmware")
    if args.tui and args.no_socket:
        raise UsageError("--tui: needs the control socket (drop --no-socket)")
    return asyncio.run(run_board(cfg, args.config, with_socket=not args.no_socket,
                                 with_tui=args.tui))


# ------------------------------------------------------------------------------ CLI

def add_cli(sub) -> None:
    p = sub.add_parser("sim", help="closed-loop simulation (simulated camera and firmware)",
                       description="Run the controller against the simulated gimbal: rendered "
                                   "camera, simulated firmware behind a real pty. Virtual clock "
                                   "(deterministic for a seed) unless --realtime.")
    p.add_argument("--config", default=str(SIM_CONFIG), help=f"config file (default {SIM_CONFIG})")
    p.add_argument("--duration", type=positive_float, metavar="S",
                   help="simulated seconds (default sim.duration_s)")
    p.add_argument("--scene", metavar="PATH", help="scene image (PNG/JPEG); default built-in texture")
    p.add_argument("--motion", metavar="NAME|CSV",
                   help="base motion: still, steps, sine, handheld, or a CSV t_s,yaw_deg,pitch_deg,roll_deg")
    p.add_argument("--seed", type=_seed, help="seed of the motion and sensor noise")
    p.add_argument("--law", choices=("proportional", "feedforward", "pid"),
                   help="control law (default control.law)")
    p.add_argument("--mode", choices=MODES,
                   help="control mode (default control.mode; docs/modes.md)")
    p.add_argument("--slew-yaw-deg", type=degrees, metavar="D",
                   help="slew mode: save the start view, point the gimbal away by D deg of yaw, "
                        "slew back (report: slew_time_s, planned_time_s, final_error_deg, "
                        "overshoot_deg)")
    p.add_argument("--initial-offset-deg", type=degrees, metavar="D",
                   help="start the gimbal D deg (yaw) off the reference pose (home); the "
                        "report's final_error_deg is to that pose (dct servos to its view)")
    p.add_argument("--realtime", action="store_true", help="run at wall-clock pace (demos, UI)")
    p.add_argument("--tui", action="store_true", help="with --realtime: attach the touchscreen UI")
    p.add_argument("--report", metavar="FILE.json", help="write the JSON report")
    p.add_argument("--record", metavar="DIR", help="write per-frame records (NPZ + JSON header)")
    p.add_argument("--quiet", action="store_true", help="only warnings in the log")
    p.set_defaults(func=_guard(cmd_sim))

    r = sub.add_parser("run", help="run the controller on the board (camera + Arduino)")
    r.add_argument("--config", default=str(DEFAULT_CONFIG), help=f"config file (default {DEFAULT_CONFIG})")
    r.add_argument("--no-socket", action="store_true", help="no control socket (no UI can attach)")
    r.add_argument("--tui", action="store_true",
                   help="also start the touchscreen UI on this terminal (its own process, so it "
                        "cannot slow the control loop)")
    r.set_defaults(func=_guard(cmd_run))


def _guard(fn):
    def wrapped(args):
        try:
            return fn(args)
        except UsageError as exc:
            print(f"gimbal-vbac {args.command}: {exc}" if "\n" not in str(exc) else str(exc),
                  file=sys.stderr)
            return EXIT_USAGE
    return wrapped
