"""The online loop estimate against the plant file (pure; docs/identify.md, "Online").

While holding, the feed-forward law keeps estimating the camera latency and the servo lag
from the tracking residual (control/loop_estimate.py). :class:`DriftWatch` compares that
estimate with what ``identify`` measured: when it is off by more than the plant file's
uncertainty plus the estimator's own resolution, the plant has changed (or the plant file is
stale), and the controller says so in its log and in the telemetry message. Nothing is
written back: identifying again is the operator's decision.

The estimate is compared only once the estimator has moved and confirmed a value (before
that it *is* the plant file's value). Times in s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from .plant_file import PlantFile

__all__ = ["DriftWatch", "Drift", "ESTIMATOR_RESOLUTION"]

# The loop estimator's finest candidate step is 5 % of its estimate (LoopEstimator
# .FINE_FACTORS): a difference below that is the estimator's rounding, not drift.
ESTIMATOR_RESOLUTION = 0.05


@dataclass(frozen=True)
class Drift:
    """What drifted, one line for the log and the UI."""

    quantity: str               # camera_latency_s | servo_lag_s
    estimate_s: float
    file_s: float
    tolerance_s: float

    @property
    def text(self) -> str:
        name = {"camera_latency_s": "camera latency", "servo_lag_s": "servo lag"}[self.quantity]
        return (f"loop estimate off the plant file: {name} {self.estimate_s * 1e3:.1f} ms, the "
                f"file says {self.file_s * 1e3:.1f} +- {self.tolerance_s * 1e3:.1f} ms "
                f"(identify again?)")


class DriftWatch:
    """Compare each new online estimate with the plant file; report changes of state."""

    def __init__(self, plant: PlantFile):
        self.plant = plant
        self.drift: tuple[Drift, ...] = ()

    def tolerance(self, quantity: str) -> float:
        p = self.plant
        value, unc = {"camera_latency_s": (p.camera_latency_s, p.camera_latency_uncertainty_s),
                      "servo_lag_s": (p.servo_lag_s, p.servo_lag_uncertainty_s)}[quantity]
        return unc + ESTIMATOR_RESOLUTION * value

    def update(self, latency_s: float, lag_s: float, converged: bool,
               updates: int) -> Optional[str]:
        """A new estimate; returns a line to log when the drift state changed (drifted, or
        back within the file's values), else None."""
        if not converged or updates == 0:
            return None
        found = []
        for quantity, est, ref in (("camera_latency_s", latency_s, self.plant.camera_latency_s),
                                   ("servo_lag_s", lag_s, self.plant.servo_lag_s)):
            tol = self.tolerance(quantity)
            if abs(est - ref) > tol:
                found.append(Drift(quantity, est, ref, tol))
        was = {d.quantity for d in self.drift}
        self.drift = tuple(found)
        now = {d.quantity for d in found}
        if now == was:
            return None
        if found:
            return "; ".join(d.text for d in found)
        return "loop estimate back within the plant file's values"

    @property
    def text(self) -> str:
        return "; ".join(d.text for d in self.drift)
