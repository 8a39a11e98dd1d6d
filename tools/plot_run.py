#!/usr/bin/env python3
"""Plot a run recorded with `gimbal-vbac sim --record DIR` to a PNG (`run` records nothing).

Three panels over time, like the thesis figures 5.6, 5.11 and 5.12:
  1. pointing error: ground truth ``true_error_deg`` (simulator only) and the controller's
     estimate ``error_deg`` from the homography, deg;
  2. joint angles: commanded setpoints ``q_cmd_deg`` (yaw, pitch, roll), deg;
  3. joint rates: commanded ``q_dot_deg_s``, deg/s.
Time is relative to the first record; state changes are marked in the error panel.

Needs matplotlib (the 'plot' extra: pip install 'gimbal_vbac[plot]'). A directory that is not
a recorded run, or missing matplotlib, gives a one-line error and exit status 2.

Usage: python tools/plot_run.py DIR [-o OUT.png] [--title TEXT]   (default OUT: DIR/run.png)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gimbal_vbac.service.recorder import read_run  # noqa: E402

EXIT_USAGE = 2
JOINTS = ("q1 yaw", "q2 pitch", "q3 roll")


def load_run(directory: str) -> tuple[dict, dict]:
    """The run's header and arrays, checked (fields, shapes, types); ValueError with one line
    naming the file and field otherwise. Needs no matplotlib."""
    header, a = read_run(directory)
    for key in ("t_s", "true_error_deg", "error_deg", "q_cmd_deg", "q_dot_deg_s"):
        if key not in a:
            raise ValueError(f"{directory}: not a recorded run: no field {key!r}")
    _check_shapes(directory, a)
    for key in ("report", "config", "state_names"):
        want = list if key == "state_names" else dict
        if header.get(key) is not None and not isinstance(header[key], want):
            raise ValueError(f"{directory}: header.json: {key}: expected a JSON "
                             f"{'list' if want is list else 'object'}, got "
                             f"{type(header[key]).__name__}")
    ctl = (header.get("config") or {}).get("control")
    if ctl is not None and not isinstance(ctl, dict):
        raise ValueError(f"{directory}: header.json: config.control: expected a JSON object, "
                         f"got {type(ctl).__name__}")
    return header, a


def plot_run(directory: str, out: str, title: str | None = None) -> Path:
    """Write the PNG; raises ValueError for a bad run directory, ImportError without matplotlib."""
    header, a = load_run(directory)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = a["t_s"] - (a["t_s"][0] if len(a["t_s"]) else 0.0)
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    truth = a["true_error_deg"]
    if np.isfinite(truth).any():
        ax[0].plot(t, truth, lw=0.9, color="tab:blue", label="true error (simulator)")
    ax[0].plot(t, a["error_deg"], lw=0.8, color="tab:orange", alpha=0.8,
               label="estimate (homography)")
    states = a.get("state")
    names = header.get("state_names") or []
    if states is not None and len(states):
        change = np.flatnonzero(np.diff(states.astype(int))) + 1
        for i in change:
            ax[0].axvline(t[i], color="grey", lw=0.6, ls=":")
            name = names[int(states[i])] if int(states[i]) < len(names) else str(int(states[i]))
            ax[0].annotate(name, (t[i], 1.0), xycoords=("data", "axes fraction"), fontsize=7,
                           rotation=90, va="top", ha="right", color="grey")
    ax[0].set_ylabel("pointing error (deg)")
    ax[0].legend(fontsize=8, loc="upper right")
    for j in range(3):
        ax[1].plot(t, a["q_cmd_deg"][:, j], lw=0.9, label=JOINTS[j])
        ax[2].plot(t, a["q_dot_deg_s"][:, j], lw=0.8, label=JOINTS[j])
    ax[1].set_ylabel("joint angle (deg)")
    ax[2].set_ylabel("joint rate (deg/s)")
    ax[2].set_xlabel("time (s)")
    for x in ax[1:]:
        x.legend(fontsize=8, loc="upper right", ncol=3)
    for x in ax:
        x.grid(True, alpha=0.3)
    rep = header.get("report") or {}
    cfg = header.get("config") or {}
    if title is None:
        law = rep.get("law") or (cfg.get("control") or {}).get("law", "")
        prof = rep.get("profile", "")
        title = f"{Path(directory).name}: {prof} {law}".strip()
        rms, mx = rep.get("rms_error_deg"), rep.get("max_error_deg")
        if isinstance(rms, (int, float)) and isinstance(mx, (int, float)):
            title += f" (RMS {rms:.3f} deg, max {mx:.3f} deg)"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(out)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _check_shapes(directory: str, a: dict) -> None:
    """Every field is per record: n values (t_s, errors, state), or n x 3 (joints)."""
    t = a["t_s"]
    if t.ndim != 1 or not np.issubdtype(t.dtype, np.number):
        raise ValueError(f"{directory}: records.npz: t_s: expected a 1-D array of numbers, got "
                         f"shape {t.shape}, dtype {t.dtype}")
    n = t.shape[0]
    for key in ("true_error_deg", "error_deg", "state", "q_cmd_deg", "q_dot_deg_s"):
        if key in a and not np.issubdtype(a[key].dtype, np.number):
            raise ValueError(f"{directory}: records.npz: {key}: expected numbers, got dtype "
                             f"{a[key].dtype}")
    for key in ("true_error_deg", "error_deg", "state"):
        if key in a and a[key].shape != (n,):
            raise ValueError(f"{directory}: records.npz: {key}: expected shape ({n},) like t_s, "
                             f"got {a[key].shape}")
    for key in ("q_cmd_deg", "q_dot_deg_s"):
        if a[key].shape != (n, 3):
            raise ValueError(f"{directory}: records.npz: {key}: expected shape ({n}, 3) "
                             f"(three joints per record), got {a[key].shape}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", help="run directory (records.npz + header.json)")
    ap.add_argument("-o", "--out", help="PNG to write (default DIR/run.png)")
    ap.add_argument("--title", help="figure title")
    args = ap.parse_args(argv)
    if not Path(args.dir).is_dir():
        print(f"plot_run: {args.dir}: not a recorded run: no such directory", file=sys.stderr)
        return EXIT_USAGE
    try:
        load_run(args.dir)                    # a bad run is said first, matplotlib or not
    except ValueError as exc:
        print(f"plot_run: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("plot_run: matplotlib is missing: install the 'plot' extra "
              "(pip install 'gimbal_vbac[plot]')", file=sys.stderr)
        return EXIT_USAGE
    out = args.out or str(Path(args.dir) / "run.png")
    if not Path(out).parent.is_dir():
        print(f"plot_run: output directory does not exist: {str(Path(out).parent)!r}",
              file=sys.stderr)
        return EXIT_USAGE
    try:
        path = plot_run(args.dir, out, args.title)
    except ValueError as exc:
        print(f"plot_run: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"plot written to {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
