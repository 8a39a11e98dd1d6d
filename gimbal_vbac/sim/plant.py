"""The simulated plant: what the real servos and camera do, as opposed to what the controller's
config says they do (docs/simulator.md, "The plant box").

A :class:`Plant` is one draw of every parameter the controller models (camera latency, servo
response, actuation delay) and of those it does not (deadband, backlash, scale errors,
latency jitter, late and dropped frames, exposure changes, sensor noise). ``sim.plant``:

- ``nominal``: the plant the ``sim.*`` keys describe (today's defaults: a first-order 20 ms
  servo lag, one frame of camera latency; the controller's own model of the plant);
- ``random``: every parameter drawn from :data:`BOX` with ``sim.plant_seed`` (the ``sim.*``
  plant keys are then not used).

The box's ranges and their sources (servo datasheets, published measurements of hobby
servos and USB cameras) are in docs/simulator.md; :data:`BOX` is the one place the numbers
live. Units: seconds, degrees, microseconds of pulse, grey levels, as the names say.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..config import Config

__all__ = ["ServoPlant", "CameraPlant", "Plant", "BOX", "make_plant", "nominal_plant",
           "random_plant", "equivalent_lag_s"]


@dataclass(frozen=True)
class ServoPlant:
    """One servo as it really is."""

    natural_hz: Optional[float]     # second-order response; None: first-order with lag_s
    damping: float                  # zeta of the second-order response
    lag_s: float                    # first-order time constant (natural_hz None)
    rate_deg_s: float               # slew-rate limit of the output shaft
    deadband_us: float              # half-width: a pulse change within it does not move the servo
    backlash_deg: float             # total play between the horn and the camera stage
    scale: float                    # true us_per_deg / the config's us_per_deg
    centre_offset_us: float         # true centre pulse - the config's centre_pulse_us
    dead_time_s: float              # a new pulse acts this long after it starts


@dataclass(frozen=True)
class CameraPlant:
    """The camera's timing and image as they really are."""

    latency_s: float                # mid-exposure -> capture stamp, mean
    jitter_s: float                 # standard deviation of that delay, frame to frame
    late_fraction: float            # frames delivered one frame period late
    drop_fraction: float            # frames lost (in bursts)
    exposure_step: float            # largest relative brightness change of an exposure step
    noise_sigma: float              # sensor noise, grey levels


@dataclass(frozen=True)
class Plant:
    servos: tuple[ServoPlant, ServoPlant, ServoPlant]
    camera: CameraPlant
    name: str = "nominal"           # 'nominal' or 'random:<seed>'

    def to_dict(self) -> dict:
        """JSON-able (the sim report's ``plant``)."""
        return {"name": self.name, "camera": dataclasses.asdict(self.camera),
                "servos": [dataclasses.asdict(s) for s in self.servos]}


def equivalent_lag_s(s: ServoPlant) -> float:
    """The servo's small-signal lag as a first-order time constant: 2 zeta / wn for a
    second-order response (the delay of its ramp response), else lag_s."""
    if s.natural_hz is None:
        return s.lag_s
    return 2.0 * s.damping / (2.0 * math.pi * s.natural_hz)


# --------------------------------------------------------------------------------------------
# The box: (low, nominal, high) per parameter. Sources and reasoning: docs/simulator.md.
# --------------------------------------------------------------------------------------------

BOX: dict[str, tuple[float, float, float]] = {
    # servo (drawn per servo)
    "servo_natural_hz": (6.0, 10.8, 15.0),      # SG90 fit 10.8 Hz (small steps), S9202 6.1 Hz
    "servo_damping": (0.5, 0.75, 0.9),          # SG90 0.76, S9202 0.51
    "servo_rate_deg_s": (260.0, 550.0, 750.0),  # datasheets, 4.8-6 V, no load
    # half of the datasheets' 1-5 us dead band width (MG90S, HS-311, MG995: the metal-gear
    # class a gimbal is built with; the SG90's 7 us and a 20 us outlier are outside the box)
    "servo_deadband_us": (0.5, 1.5, 2.5),
    # total play of a metal-gear micro servo (bus-servo free play ~1 deg, a forum reversal
    # test 1-3 deg including the dead band): up to 0.5 deg in the box (docs/simulator.md)
    "servo_backlash_deg": (0.0, 0.25, 0.5),
    "servo_scale_error": (-0.10, 0.0, 0.10),    # unit-to-unit: no measurement found (proposal)
    "servo_centre_offset_us": (-20.0, 0.0, 20.0),   # centres 1450-1520 us across makes
    "servo_dead_time_s": (0.0, 0.002, 0.005),   # pulse measurement + servo electronics
    # camera (drawn once)
    "camera_latency_s": (0.011, 0.022, 0.067),  # 0.5-3 frames at 45 fps (USB UVC measurements)
    "camera_jitter_s": (0.0002, 0.001, 0.005),  # USB3 variable latency < 5 ms
    "frame_late_fraction": (0.0, 0.001, 0.02),  # bursts of 1 % on uvcvideo
    "frame_drop_fraction": (0.0, 0.001, 0.02),
    "exposure_step": (0.0, 0.03, 0.09),         # <= 1/8 stop per frame (auto exposure)
    "noise_sigma": (1.0, 2.5, 5.0),             # MT9M031 EMVA 1288 figures, 8-bit
}


def nominal_plant(cfg: Config) -> Plant:
    """The plant the ``sim.*`` keys describe, the same for the three servos."""
    sim = cfg.sim
    servos = tuple(ServoPlant(
        natural_hz=sim.servo_natural_hz, damping=sim.servo_damping, lag_s=sim.servo_lag_s,
        rate_deg_s=sim.servo_rate_deg_s if sim.servo_rate_deg_s is not None else s.max_speed_deg_s,
        deadband_us=sim.servo_deadband_us, backlash_deg=sim.servo_backlash_deg,
        scale=1.0 + sim.servo_scale_error, centre_offset_us=0.0,
        dead_time_s=sim.servo_dead_time_ms / 1e3) for s in cfg.servos)
    camera = CameraPlant(latency_s=sim.latency_frames / cfg.camera.fps,
                         jitter_s=sim.camera_jitter_ms / 1e3,
                         late_fraction=sim.frame_late_fraction,
                         drop_fraction=sim.frame_drop_fraction,
                         exposure_step=sim.exposure_step, noise_sigma=sim.noise_sigma)
    return Plant(servos, camera, "nominal")


def random_plant(cfg: Config, seed: int) -> Plant:
    """One plant drawn uniformly from :data:`BOX` (each servo on its own), reproducible for a
    seed. The camera latency is drawn uniformly in frames' log scale, so 0.5-1 frame is as
    likely as 1-2 frames (the controller's model, one frame, sits in the middle)."""
    rng = np.random.default_rng([int(seed), 0x504C])    # 'PL': plant stream
    u = lambda key: float(rng.uniform(BOX[key][0], BOX[key][2]))  # noqa: E731
    servos = []
    for _ in range(3):
        servos.append(ServoPlant(
            natural_hz=u("servo_natural_hz"), damping=u("servo_damping"), lag_s=0.0,
            rate_deg_s=u("servo_rate_deg_s"), deadband_us=u("servo_deadband_us"),
            backlash_deg=u("servo_backlash_deg"), scale=1.0 + u("servo_scale_error"),
            centre_offset_us=u("servo_centre_offset_us"), dead_time_s=u("servo_dead_time_s")))
    lo, _, hi = BOX["camera_latency_s"]
    latency = math.exp(rng.uniform(math.log(lo), math.log(hi)))
    camera = CameraPlant(latency_s=latency, jitter_s=u("camera_jitter_s"),
                         late_fraction=u("frame_late_fraction"),
                         drop_fraction=u("frame_drop_fraction"),
                         exposure_step=u("exposure_step"), noise_sigma=u("noise_sigma"))
    return Plant(tuple(servos), camera, f"random:{int(seed)}")


def make_plant(cfg: Config) -> Plant:
    """The plant ``sim.plant`` names."""
    if cfg.sim.plant == "random":
        return random_plant(cfg, cfg.sim.plant_seed)
    return nominal_plant(cfg)
