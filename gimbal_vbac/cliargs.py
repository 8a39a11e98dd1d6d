"""argparse value types shared by the subcommands: finite numbers only, one-line errors.

argparse reports a failed type as ``PROG: --flag: <message>`` (cli.OneLineParser), so each
message says what was expected and what was given.
"""

from __future__ import annotations

import argparse
import math
import sys


def number(text: str, *, what: str = "a number", positive: bool = False) -> float:
    """Parse a finite float (> 0 when ``positive``) or raise ArgumentTypeError."""
    want = f"{what} > 0" if positive else what
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}") from None
    if positive and not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}")
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected {what.replace('a ', 'a finite ', 1)}, got {text!r}")
    return v


def finite_float(text: str) -> float:
    return number(text)


def positive_float(text: str) -> float:
    return number(text, positive=True)


def degrees(text: str) -> float:
    return number(text, what="a number of degrees")


def positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if n <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return n


def load_config_or_exit(path: str):
    """load_config for a command-line tool: on a bad file, its error lines on stderr and
    exit status 2 (as ``gimbal-vbac config check``), not a traceback."""
    from .config import ConfigError, load_config
    try:
        return load_config(path)
    except ConfigError as exc:
        for line in exc.errors:
            print(line, file=sys.stderr)
        raise SystemExit(2) from None
