"""Command line: ``gimbal-vbac SUBCOMMAND``. Only subcommands that work are registered.

Exit codes: 0 success, 1 runtime failure, 2 bad input (config, CLI flags, files).
"""

from __future__ import annotations

import argparse
import logging
import sys

import yaml

from . import __version__
from .errors import EXIT_OK, EXIT_USAGE
from .config import DEFAULT_CONFIG, ConfigError, config_to_dict, load_config, render_reference
from .logsetup import configure_opencv_log



def _cmd_config_check(args: argparse.Namespace) -> int:
    from .camera.model import CalibrationError, load_calibration
    try:
        cfg = load_config(args.file)
    except ConfigError as exc:
        for line in exc.errors:
            print(line, file=sys.stderr)
        return EXIT_USAGE
    try:                              # the calibration it names must load too
        load_calibration(cfg.calibration.file)
    except CalibrationError as exc:
        print(f"{args.file}: calibration.file: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"# {args.file}: valid; effective configuration:")
    print(yaml.safe_dump(config_to_dict(cfg), sort_keys=False, default_flow_style=None), end="")
    return EXIT_OK


def _cmd_config_reference(args: argparse.Namespace) -> int:
    print(render_reference())
    return EXIT_OK


def _cmd_demo(args: argparse.Namespace) -> int:
    from .sim.demo import run_demo

    return run_demo(args)


class OneLineParser(argparse.ArgumentParser):
    """Bad flags give one line naming the flag and what was expected, and exit 2."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: {message.replace('argument ', '', 1)}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="gimbal-vbac",
        description="Vision-based attitude control for a 3-servo camera gimbal.")
    parser.add_argument("--version", action="version", version=f"gimbal-vbac {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p_cfg = sub.add_parser("config", help="validate or document configuration files")
    cfg_sub = p_cfg.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    p_check = cfg_sub.add_parser("check", help="validate a config file and print the effective config")
    p_check.add_argument("file", nargs="?", default=str(DEFAULT_CONFIG),
                         help=f"config file (default: {DEFAULT_CONFIG})")
    p_check.set_defaults(func=_cmd_config_check)
    p_ref = cfg_sub.add_parser("reference", help="print the config reference (docs/config.md)")
    p_ref.set_defaults(func=_cmd_config_reference)
    from .sim.demo import add_demo_arguments

    p_demo = sub.add_parser("demo", help="kinematic closed loop of the IBVS law (perfect actuation)")
    add_demo_arguments(p_demo)
    p_demo.set_defaults(func=_cmd_demo)

    from .tui import add_cli as add_tui_cli

    add_tui_cli(sub)

    from .tui.web import add_cli as add_web_cli

    add_web_cli(sub)

    from .camera.calibrate import add_cli as add_calibrate_cli

    add_calibrate_cli(sub)

    from .sim.target import add_cli as add_simtarget_cli

    add_simtarget_cli(sub)

    from .sim.cli import add_cli as add_sim_cli

    add_sim_cli(sub)

    from .service.board import add_cli as add_run_cli

    add_run_cli(sub)

    from .ident.cli import add_cli as add_identify_cli

    add_identify_cli(sub)

    from .tui.calibrate_cli import add_cli as add_calibrate_servos_cli

    add_calibrate_servos_cli(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    from .tui.launch import start_early, stop_early
    start_early(argv)          # `sim/run --tui`: the UI draws before the heavy imports
    try:
        # OpenCV's own warnings stay out of our one-line errors from the start (each
        # subcommand's setup_logging then sets the level it logs at; logsetup.py says why)
        configure_opencv_log(logging.INFO)
        parser = build_parser()
        args = parser.parse_args(argv)
        try:
            return args.func(args)
        except KeyboardInterrupt:
            return 130
    finally:
        stop_early()


if __name__ == "__main__":
    sys.exit(main())
