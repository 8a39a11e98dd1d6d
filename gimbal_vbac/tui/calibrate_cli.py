"""``gimbal-vbac calibrate-servos`` (the screen: :mod:`gimbal_vbac.tui.calibrate_servos`;
Textual is imported only when the command runs)."""

from __future__ import annotations

import argparse

from ..cliargs import load_config_or_exit
from ..config import DEFAULT_CONFIG
from ..errors import EXIT_OK

__all__ = ["add_cli"]


def add_cli(sub) -> None:
    p = sub.add_parser("calibrate-servos", help="jog each servo, mark its range, centre and "
                                                "direction, save them (config + firmware)",
                       description="Touch screen to calibrate the servos by hand: jog in us "
                                   "steps, mark min / max / centre and the direction, run a "
                                   "test sweep; Save writes the servos section of the config "
                                   "and the firmware's calibration (SET_CALIBRATION, "
                                   "SAVE_CALIBRATION). The controller must not be running "
                                   "(it holds the serial port).")
    p.add_argument("--config", default=str(DEFAULT_CONFIG),
                   help=f"config file, also where the servos are saved (default {DEFAULT_CONFIG})")
    p.set_defaults(func=_cmd)


def _cmd(args: argparse.Namespace) -> int:
    cfg = load_config_or_exit(args.config)          # a bad file: its lines, exit 2
    from .calibrate_servos import CalibrateServosApp, ServoBench
    CalibrateServosApp(ServoBench(cfg), args.config).run()
    return EXIT_OK
