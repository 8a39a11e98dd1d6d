"""``gimbal-vbac sim``: the closed-loop simulation from the command line.

Flags are checked before anything runs (a bad --report directory or --record path fails
at once, not after the run); the run itself is :func:`gimbal_vbac.sim.closed_loop.simulate`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import sys
import tempfile
from contextlib import asynccontextmanager
from pathlib import Path

from ..cliargs import degrees, load_config_for_cli, positive_float, seed, usage_guard
from ..config import SIM_CONFIG, Config, replace_in
from ..errors import EXIT_OK, UsageError
from ..fileio import atomic_write
from ..logsetup import setup_logging
from ..vocabulary import LAWS, MODES, MOTION_PROFILES
from ..service.mavlink import mavlink_endpoint_arg
from .closed_loop import PROGRESS_MIN_DURATION_S, make_world, sim_config, simulate
from .harness import INJECT_KINDS, FaultPlan
from .report import summary_text

__all__ = ["add_cli", "cmd_sim"]


def _motion_arg(motion: str | None) -> str | None:
    """--motion: a profile name, or an existing .csv file (made absolute)."""
    if motion is None or motion in MOTION_PROFILES:
        return motion
    if not motion.lower().endswith(".csv"):
        raise UsageError(f"--motion: expected one of {', '.join(MOTION_PROFILES)} or a .csv file, "
                         f"got {motion!r}")
    if not Path(motion).is_file():
        raise UsageError(f"--motion: file not found: {motion!r}")
    return str(Path(motion).resolve())


def _check_scenario_flags(args: argparse.Namespace, mode: str) -> None:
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


def _inject_arg(specs: list[str], cfg: Config):
    """--inject: the fault plan, and the faults to report; one-line errors."""
    if not specs:
        return None, None
    if cfg.sim.realtime:
        raise UsageError("--inject: the virtual clock only (not with --realtime)")
    try:
        plan, injected = FaultPlan.parse(specs)
    except ValueError as exc:
        raise UsageError(f"--inject: {exc}") from None
    for kind, t, dur in injected:
        if t + dur > cfg.sim.duration_s:
            raise UsageError(f"--inject: {kind}@{t:g}+{dur:g} ends after the run "
                             f"({cfg.sim.duration_s:g} s)")
    return plan, injected


def cmd_sim(args: argparse.Namespace) -> int:
    cfg = load_config_for_cli(args.config)
    level = "WARNING" if args.quiet else cfg.logging.level
    _check_output_paths(args)
    motion = _motion_arg(args.motion)
    if args.scene is not None and not Path(args.scene).is_file():
        raise UsageError(f"--scene: file not found: {args.scene!r}")
    if args.tui and not args.realtime:
        raise UsageError("--tui: needs --realtime (the UI follows the wall clock)")
    if args.socket is not None:
        _check_socket_arg(args)
    if args.mavlink is not None:
        cfg = replace_in(cfg, "mavlink.endpoint", mavlink_endpoint_arg(args.mavlink))
    ui = None
    if args.tui:
        # The UI first: it draws "starting…" while the world is built; the log goes where
        # the UI is not (docs/ui.md, "The terminal belongs to the UI").
        from ..tui.launch import UiProcess, log_while_ui_owns_terminal, take_early
        ui = take_early("sim")          # started by cli.main before the imports, normally
        if ui is None:
            where = log_while_ui_owns_terminal(cfg, level)
            sock = args.socket or os.path.join(tempfile.mkdtemp(prefix="gimbal-vbac-"),
                                               "control.sock")
            ui = UiProcess(sock, args.config, where)
            ui.start()
    else:
        setup_logging(level)
    try:
        return _sim(args, cfg, motion, ui)
    finally:
        if ui is not None:
            ui.stop()


def _sim(args: argparse.Namespace, cfg: Config, motion: str | None, ui) -> int:
    cfg = sim_config(cfg, duration_s=args.duration, scene=args.scene,
                     motion=motion, seed=args.seed, law=args.law,
                     realtime=True if args.realtime else None, mode=args.mode)
    _check_scenario_flags(args, cfg.control.mode)
    faults, injected = _inject_arg(args.inject, cfg)
    world = make_world(cfg)
    server = _socket_server(cfg, args.config, args.socket, ui) \
        if (ui is not None or args.socket) else None
    # A progress line on a terminal for long virtual-clock runs (a real-time run is its own
    # progress; a pipe or file gets only the summary).
    progress = sys.stderr if (not cfg.sim.realtime and not args.quiet
                              and cfg.sim.duration_s > PROGRESS_MIN_DURATION_S
                              and sys.stderr.isatty()) else None
    from ..service.socket_server import ControlSocketError
    try:
        res = asyncio.run(simulate(cfg, record_dir=args.record, config_path=args.config,
                                   world=world, server=server,
                                   initial_offset_deg=args.initial_offset_deg,
                                   slew_yaw_deg=args.slew_yaw_deg, faults=faults,
                                   injected=injected, progress=progress))
    except ControlSocketError as exc:       # raised before the run starts
        raise UsageError(f"--socket: {exc}") from None
    print(summary_text(res.report, res.wall_s))
    if args.report:
        atomic_write(args.report, json.dumps(res.report, indent=2) + "\n")
        print(f"report written to {args.report}")
    return EXIT_OK


def _check_output_paths(args: argparse.Namespace) -> None:
    """--report FILE and --record DIR are checked before the run, not after it (a run of
    minutes must not be lost to a typo)."""
    if args.report:
        rp = Path(args.report)
        if rp.is_dir():
            raise UsageError(f"--report: {args.report!r} is a directory; expected a file name "
                             f"(e.g. {str(rp / 'report.json')!r})")
        if not rp.parent.is_dir():
            raise UsageError(f"--report: directory does not exist: {str(rp.parent)!r}")
        if not os.access(rp.parent, os.W_OK | os.X_OK):
            raise UsageError(f"--report: directory {str(rp.parent)!r} is not writable")
    if args.record:
        d = Path(args.record)
        if d.exists() and not d.is_dir():
            raise UsageError(f"--record: {args.record!r} exists and is not a directory; "
                             f"expected a directory for records.npz and header.json")
        existing = d
        while not existing.exists() and existing != existing.parent:
            existing = existing.parent        # write_run creates the missing directories
        if not existing.is_dir():
            raise UsageError(f"--record: {str(existing)!r} is not a directory")
        if not os.access(existing, os.W_OK | os.X_OK):
            raise UsageError(f"--record: directory {str(existing)!r} is not writable")


def _check_socket_arg(args: argparse.Namespace) -> None:
    """--socket PATH: with --realtime, in an existing directory, not over a file that is not
    a socket (a stale socket file is replaced by the server; a live one is refused)."""
    if not args.realtime:
        raise UsageError("--socket: needs --realtime (clients follow the wall clock)")
    p = Path(args.socket)
    if not p.parent.is_dir():
        raise UsageError(f"--socket: directory does not exist: {str(p.parent)!r}")
    if p.exists() and not p.is_socket():
        raise UsageError(f"--socket: {str(p)!r} exists and is not a socket")


def _socket_server(cfg: Config, config_path: str, path: str | None, ui):
    """The control socket, at ``path`` (--socket) or where the UI of --tui waits on it; the
    UI runs in its own process (timing isolation) and ends with the run."""
    from ..service.socket_server import ControlServer

    sock = ui.args[ui.args.index("--socket") + 1] if ui is not None else path
    tcfg = replace_in(cfg, "telemetry.socket_path", sock).telemetry

    @asynccontextmanager
    async def serve(controller):
        async with ControlServer(controller, tcfg, config_path=config_path, command_config=cfg):
            try:
                yield
            finally:
                if ui is not None:
                    ui.stop()

    return serve


def add_cli(sub) -> None:
    """Register ``sim`` on the main parser's subcommands."""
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
    p.add_argument("--seed", type=seed, help="seed of the motion and sensor noise")
    p.add_argument("--law", choices=LAWS, help="control law (default control.law)")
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
    p.add_argument("--socket", metavar="PATH",
                   help="with --realtime: serve the control socket at PATH (docs/ui.md) for "
                        "other clients; with --tui the UI uses it too")
    p.add_argument("--mavlink", metavar="ENDPOINT",
                   help="MAVLink gimbal endpoint, a pymavlink connection string such as "
                        "udpout:127.0.0.1:14550 (default mavlink.endpoint; docs/mavlink.md)")
    p.add_argument("--report", metavar="FILE.json", help="write the JSON report")
    p.add_argument("--record", metavar="DIR", help="write per-frame records (NPZ + JSON header)")
    p.add_argument("--inject", action="append", metavar="KIND@T[+DUR]", default=[],
                   help="inject a fault at T for DUR simulated seconds (repeatable; virtual "
                        "clock only): " + ", ".join(INJECT_KINDS) + "; the report's "
                        "'injected' says when each was noticed and recovered from")
    p.add_argument("--quiet", action="store_true", help="only warnings in the log")
    p.set_defaults(func=usage_guard(cmd_sim))
