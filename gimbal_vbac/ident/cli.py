"""``gimbal-vbac identify``: measure the plant on the device, write the plant file
(docs/identify.md).

The same command runs on the board (``camera.source`` v4l2: the camera and the Arduino) and
on the simulated gimbal (``camera.source: sim``, e.g. ``--config configs/sim.yaml``: the
virtual-time simulator with the plant ``sim.plant`` / ``--plant-seed`` describes, the base
``--motion``, still by default). Exit status: 0 written; 1 refused (the scene, the base, a
poor fit, the link) or a calibration error (the file is then not written); 2 bad flags or
config.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import sys
from pathlib import Path

from ..cliargs import load_config_for_cli, positive_float, seed, usage_guard
from ..config import DEFAULT_CONFIG, Config, replace_in
from ..errors import EXIT_FAILURE, EXIT_OK, UsageError
from ..logsetup import setup_logging
from ..vocabulary import MOTION_PROFILES
from .plant_file import JOINT_ROLES, write_plant_file
from .procedure import IdentifyError, IdentifyResult
from .rig import is_sim, make_identifier, rig_for

__all__ = ["add_cli", "cmd_identify", "parse_joints", "fit_lines", "identify"]

AMPLITUDE_RANGE_DEG = (0.5, 10.0)


def parse_joints(text: str) -> tuple[int, ...]:
    """--joints yaw,pitch,roll -> joint indices, in the order given, no repeats."""
    out = []
    for name in (p.strip() for p in text.split(",")):
        if name not in JOINT_ROLES:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list of "
                                             f"{', '.join(JOINT_ROLES)}, got {name!r}")
        j = JOINT_ROLES.index(name)
        if j in out:
            raise argparse.ArgumentTypeError(f"{name!r} given twice")
        out.append(j)
    return tuple(out)


def _check_output(flag: str, path: str, suffix: str | None = None) -> None:
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{flag}: {path!r} is a directory; expected a file name")
    if suffix and p.suffix.lower() != suffix:
        raise UsageError(f"{flag}: expected a {suffix} file name, got {path!r}")
    if not p.parent.is_dir():
        raise UsageError(f"{flag}: directory does not exist: {str(p.parent)!r}")
    if not os.access(p.parent, os.W_OK | os.X_OK):
        raise UsageError(f"{flag}: directory {str(p.parent)!r} is not writable")


def fit_lines(result: IdentifyResult) -> list[str]:
    """One line per joint: every fitted value with its uncertainty or residual."""
    lines = []
    for f in result.fits:
        c = f.chosen
        se = c.se
        if c.order == 2:
            resp = (f"second order {c.natural_hz:.2f} Hz (+-{se.get('natural_hz', 0):.2f}), "
                    f"damping {c.damping:.2f} (+-{se.get('damping', 0):.2f}), lag "
                    f"{c.lag_s * 1e3:.1f} ms; residual {math.degrees(c.residual_rad):.4f} deg "
                    f"(first order, lag {f.first.lag_s * 1e3:.1f} ms: "
                    f"{math.degrees(f.first.residual_rad):.4f} deg)")
        else:
            resp = (f"first order lag {c.lag_s * 1e3:.1f} ms (+-{se.get('lag_s', 0) * 1e3:.1f}); "
                    f"residual {math.degrees(c.residual_rad):.4f} deg (second order "
                    f"{f.second.natural_hz:.1f} Hz: {math.degrees(f.second.residual_rad):.4f} deg)")
        rate = (f"rate limit {math.degrees(f.rate_rad_s):.0f} deg/s" if f.rate_rad_s is not None
                else f"rate >= {math.degrees(f.rate_seen_rad_s):.0f} deg/s (not reached)")
        db = (f"deadband {f.deadband_us:.2f} us (+-0.25)" if f.deadband_us is not None
              else "deadband > 12 us")
        scale = 1.0 / abs(c.gain) if c.gain else math.inf
        chirp = (f"chirp residual {math.degrees(f.chirp_residual_rad):.3f} deg "
                 f"({100 * f.chirp_relative:.0f} %)" if math.isfinite(f.chirp_residual_rad)
                 else "no chirp")
        lines.append(f"{f.name}: delay {c.delay_s * 1e3:.1f} ms (+-{se.get('delay_s', 0) * 1e3:.1f}), "
                     f"{resp}; {rate}; {db}; backlash {math.degrees(f.backlash_rad):.2f} deg; "
                     f"gain {c.gain:+.4f} (+-{se.get('gain', 0):.4f}: scale {scale:.3f}, "
                     f"{'direction right' if c.gain > 0 else 'direction WRONG'}); {chirp}")
    return lines


def _identify_config(cfg: Config, args: argparse.Namespace) -> Config:
    """The simulator's options: --plant-seed draws the plant, --motion moves the base."""
    if not is_sim(cfg):
        if args.plant_seed is not None or args.motion is not None:
            raise UsageError("--plant-seed/--motion: only with camera.source: sim (the "
                             "simulated gimbal)")
        return cfg
    cfg = replace_in(cfg, "sim.profile", args.motion or "still")
    if args.plant_seed is not None:
        cfg = replace_in(replace_in(cfg, "sim.plant", "random"), "sim.plant_seed", args.plant_seed)
    return cfg


async def identify(cfg: Config, *, joints=(0, 1, 2), amplitude_deg: float = 3.0, world=None,
                   progress=lambda text: None, config_path: str = "",
                   frame_hook=None) -> IdentifyResult:
    """One identification on the rig ``cfg`` names (the simulator with camera.source: sim;
    ``world``: a SimWorld to run on instead of the config's)."""
    rig = rig_for(cfg, world)
    ident = make_identifier(cfg, rig, joints=joints, amplitude_deg=amplitude_deg,
                            progress=progress, config_path=config_path, frame_hook=frame_hook)
    result = await ident.run()
    if rig.world is not None:
        result.extra["plant"] = rig.world.plant
    return result


def cmd_identify(args: argparse.Namespace) -> int:
    cfg = load_config_for_cli(args.config)
    setup_logging("WARNING" if args.quiet else cfg.logging.level)
    _check_output("--output", args.output)
    if args.plot:
        _check_output("--plot", args.plot, ".png")
        from .plot import require_matplotlib
        require_matplotlib()
    lo, hi = AMPLITUDE_RANGE_DEG
    if not lo <= args.amplitude_deg <= hi:
        raise UsageError(f"--amplitude-deg: expected {lo:g} to {hi:g} deg, got "
                         f"{args.amplitude_deg:g}")
    cfg = _identify_config(cfg, args)

    def progress(text: str) -> None:
        if not args.quiet:
            print(f"identify: {text}", file=sys.stderr, flush=True)
    try:
        result = asyncio.run(identify(cfg, joints=args.joints, amplitude_deg=args.amplitude_deg,
                                      progress=progress, config_path=args.config))
    except IdentifyError as exc:
        print(f"gimbal-vbac identify: refused: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    for line in fit_lines(result):
        print(line)
    print(f"identification took {result.duration_s:.1f} s"
          + (" of simulated time" if is_sim(cfg) else ""))
    if args.plot:
        from .plot import plot_result
        plot_result(result, args.plot)
        print(f"plot written to {args.plot}")
    if result.problems:
        for p in result.problems:
            print(f"gimbal-vbac identify: calibration error: {p.message} in {args.config}",
                  file=sys.stderr)
        print(f"gimbal-vbac identify: {args.output} not written: fix the calibration and "
              f"identify again", file=sys.stderr)
        return EXIT_FAILURE
    write_plant_file(args.output, result.plant)
    print(f"plant file written to {args.output} (control.plant_file: {args.output})")
    return EXIT_OK


def add_cli(sub) -> None:
    """Register ``identify`` on the main parser's subcommands."""
    p = sub.add_parser("identify", help="measure the loop delay, servo response, rate limit, "
                                        "deadband, scale and sign of each joint (plant file)",
                       description="Excite each joint (steps and a chirp) while the camera "
                                   "looks at a static textured scene from a still base, fit "
                                   "the loop delay and the servo response from the tracked "
                                   "homography, and write the plant file the control law "
                                   "uses (control.plant_file). With camera.source: sim it "
                                   "runs on the simulated gimbal (docs/identify.md).")
    p.add_argument("--config", default=str(DEFAULT_CONFIG),
                   help=f"config file (default {DEFAULT_CONFIG}; configs/sim.yaml: the "
                        f"simulator)")
    p.add_argument("--output", required=True, metavar="FILE.yaml", help="plant file to write")
    p.add_argument("--joints", type=parse_joints, default=(0, 1, 2), metavar="LIST",
                   help="joints to excite, comma-separated (default yaw,pitch,roll)")
    p.add_argument("--amplitude-deg", type=positive_float, default=3.0, metavar="DEG",
                   help="half-range of the excitation about the start pose (default 3)")
    p.add_argument("--plot", metavar="FILE.png", help="plot the records and the fits (needs "
                                                      "matplotlib, the 'plot' extra)")
    p.add_argument("--plant-seed", type=seed, metavar="N",
                   help="simulator only: draw the plant from the plant box with this seed")
    p.add_argument("--motion", choices=MOTION_PROFILES,
                   help="simulator only: the base's motion (default still)")
    p.add_argument("--quiet", action="store_true", help="no progress lines, warnings only")
    p.set_defaults(func=usage_guard(cmd_identify))
