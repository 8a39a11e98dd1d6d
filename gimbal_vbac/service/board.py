"""``gimbal-vbac run``: the controller on the board (V4L2 camera, the Arduino over USB, the
wall clock), with its control socket and, optionally, the touchscreen UI in its own process.
"""

from __future__ import annotations

import argparse
import asyncio
import faulthandler
import logging

from ..camera.model import CalibrationError, load_calibration
from ..camera.sources import make_source
from ..cliargs import load_config_for_cli, usage_guard
from ..clock import MonotonicClock
from ..config import DEFAULT_CONFIG, Config, replace_in
from ..errors import EXIT_FAILURE, EXIT_OK, UsageError
from ..link.ports import LinkError
from ..link.serial_link import SerialLink
from ..logsetup import setup_logging
from .controller import Controller
from .mavlink import mavlink_endpoint_arg
from .sdnotify import Notifier
from .socket_server import ControlServer, ControlSocketError

log = logging.getLogger(__name__)

__all__ = ["add_cli", "cmd_run", "run_board"]


async def run_board(cfg: Config, config_path: str, *, with_socket: bool = True,
                    with_tui: bool = False, ui=None) -> int:
    """``ui``: a started :class:`~gimbal_vbac.tui.launch.UiProcess` (``--tui``), stopped on
    the way out; ``with_tui`` without one starts it here."""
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
    controller.stop_on_signals()
    server = ControlServer(controller, cfg.telemetry, config_path=config_path,
                           command_config=cfg) if with_socket else None
    mav = None
    if with_tui and ui is None:
        from ..tui.launch import UiProcess
        ui = UiProcess(cfg.telemetry.socket_path, config_path, "this process's stderr")
        ui.start()
    try:
        if cfg.mavlink.endpoint:
            from .mavlink import MavlinkEndpoint      # pymavlink only when asked for
            mav = MavlinkEndpoint(controller, cfg)
            await mav.start()
        if server is not None:
            try:
                await server.start()
            except ControlSocketError as exc:
                log.error("%s", exc)
                return EXIT_FAILURE
        await controller.run()
    except LinkError as exc:
        log.error("%s", exc)
        return EXIT_FAILURE
    finally:
        if ui is not None:
            ui.stop()
        if server is not None:
            await server.close()
        if mav is not None:
            await mav.close()
    return EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    cfg = load_config_for_cli(args.config)
    faulthandler.enable()      # a watchdog SIGABRT dumps the stacks to the journal
    if cfg.camera.source == "sim":
        raise UsageError(f"{args.config}: camera.source: 'sim' is for `gimbal-vbac sim`; "
                         f"`run` drives real hardware (v4l2 or replay)")
    if args.mavlink is not None:
        cfg = replace_in(cfg, "mavlink.endpoint", mavlink_endpoint_arg(args.mavlink))
    if args.tui and args.no_socket:
        raise UsageError("--tui: needs the control socket (drop --no-socket)")
    ui = None
    if args.tui:
        # The UI first (it draws "starting…" at once); the log goes where the UI is not.
        from ..tui.launch import UiProcess, log_while_ui_owns_terminal, take_early
        ui = take_early("run")          # started by cli.main before the imports, normally
        if ui is None:
            where = log_while_ui_owns_terminal(cfg, cfg.logging.level)
            ui = UiProcess(cfg.telemetry.socket_path, args.config, where)
            ui.start()
    else:
        setup_logging(cfg.logging.level)
    if cfg.serial.port.startswith("sim://"):
        log.warning("serial.port is sim://: commanding the in-process simulated firmware")
    try:
        return asyncio.run(run_board(cfg, args.config, with_socket=not args.no_socket,
                                     with_tui=args.tui, ui=ui))
    finally:
        if ui is not None:
            ui.stop()


def add_cli(sub) -> None:
    """Register ``run`` on the main parser's subcommands."""
    r = sub.add_parser("run", help="run the controller on the board (camera + Arduino)")
    r.add_argument("--config", default=str(DEFAULT_CONFIG), help=f"config file (default {DEFAULT_CONFIG})")
    r.add_argument("--no-socket", action="store_true", help="no control socket (no UI can attach)")
    r.add_argument("--mavlink", metavar="ENDPOINT",
                   help="MAVLink gimbal endpoint, a pymavlink connection string "
                        "(udpout:HOST:PORT, udpin:0.0.0.0:PORT, /dev/ttyS1,57600; default "
                        "mavlink.endpoint; docs/mavlink.md)")
    r.add_argument("--tui", action="store_true",
                   help="also start the touchscreen UI on this terminal (its own process, so it "
                        "cannot slow the control loop)")
    r.set_defaults(func=usage_guard(cmd_run))
