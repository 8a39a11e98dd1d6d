"""``identify --plot``: the records and the identified model, one pair of panels per joint
(docs/identify.md, "Reading the plot"). Needs matplotlib (the 'plot' extra)."""

from __future__ import annotations

import math

import numpy as np

from ..errors import UsageError
from ..fileio import atomic_write
from .fit import whole_record_model
from .procedure import IdentifyResult

__all__ = ["require_matplotlib", "plot_result"]

PHASE_COLOURS = {"pre": "#f2f2f2", "stairs": "#e3eefa", "big": "#fbe9d0", "deadband": "#e6f4e1",
                 "chirp": "#f3e5f5", "return": "#f2f2f2"}


def require_matplotlib() -> None:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise UsageError("--plot: needs matplotlib (pip install 'gimbal_vbac[plot]', the "
                         "'plot' extra)") from None


def plot_result(result: IdentifyResult, path: str) -> None:
    """Write the plot as a PNG, atomically."""
    require_matplotlib()
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(result.fits)
    fig, axes = plt.subplots(2 * n, 1, figsize=(12, 3.6 * n),
                             gridspec_kw={"height_ratios": [3, 1] * n}, squeeze=False)
    for i, (fit, rec) in enumerate(zip(result.fits, result.records)):
        ax, axr = axes[2 * i, 0], axes[2 * i + 1, 0]
        t = rec.t_regular_s
        t0 = t[0]
        model = whole_record_model(rec, fit)
        y = rec.angle_rad
        c = fit.chosen
        # the phases, shaded where their setpoints act (plus the delay: where they are seen)
        t_eff = rec.t_period(rec.period_of(rec.t_write_s)) + c.delay_s - t0
        phases = list(rec.phase)
        starts = [k for k in range(len(phases)) if k == 0 or phases[k] != phases[k - 1]]
        for a, k in enumerate(starts):
            end = t_eff[starts[a + 1]] if a + 1 < len(starts) else t[-1] - t0
            for axis in (ax, axr):
                axis.axvspan(t_eff[k], end, color=PHASE_COLOURS.get(phases[k], "#ffffff"), lw=0)
            ax.text(t_eff[k] + 0.05, 1.0, phases[k], transform=ax.get_xaxis_transform(),
                    va="top", fontsize=8, color="#555555")
        # the command, through the config's calibration, at the time it is seen
        cmd = np.degrees(c.offset_rad + c.gain * rec.ticks * rec.tick_rad)
        ax.step(np.append(t_eff, t[-1] - t0), np.append(cmd, cmd[-1]), where="post",
                color="#999999", lw=0.8, label="commanded x gain")
        ax.plot(t - t0, np.degrees(y), ".", ms=2.5, color="#1f77b4", label="seen (homography)")
        ax.plot(t - t0, np.degrees(model), "-", lw=0.9, color="#d62728", label="model")
        ax.set_ylabel(f"{fit.name} (deg)")
        order = (f"2nd order {c.natural_hz:.1f} Hz, damping {c.damping:.2f}" if c.order == 2
                 else f"1st order, lag {c.lag_s * 1e3:.1f} ms")
        rate = (f"rate {math.degrees(fit.rate_rad_s):.0f} deg/s" if fit.rate_rad_s
                else f"rate >= {math.degrees(fit.rate_seen_rad_s):.0f} deg/s")
        db = f"deadband {fit.deadband_us:.2f} us" if fit.deadband_us is not None else "deadband > 12 us"
        ax.set_title(f"{fit.name}: delay {c.delay_s * 1e3:.1f} ms, {order}, {rate}, {db}, "
                     f"backlash {math.degrees(fit.backlash_rad):.2f} deg, gain {c.gain:+.3f}",
                     fontsize=9, loc="left")
        ax.legend(loc="lower right", fontsize=7, ncol=3)
        ax.set_xlim(0, t[-1] - t0)
        axr.plot(t - t0, np.degrees(y - model), ".", ms=2, color="#444444")
        axr.axhline(0, color="#d62728", lw=0.6)
        axr.set_xlim(0, t[-1] - t0)
        lim = max(0.02, 4 * float(np.degrees(np.std(y - model))))
        axr.set_ylim(-lim, lim)
        axr.set_ylabel("seen - model", fontsize=8)
    axes[-1, 0].set_xlabel("time from the joint's first setpoint (s, capture stamps on the "
                           "camera's frame clock)")
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)
