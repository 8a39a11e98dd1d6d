"""Joint angle <-> servo pulse width, per servo calibration (pure).

pulse_us = center_pulse_us + direction * (q_deg - zero_offset_deg) * us_per_deg,
clamped to [min_pulse_us, max_pulse_us]. The host uses it to report limits and the
simulator's servo physics uses its inverse; the firmware applies the same formula to the
calibration it holds (firmware/arduino/PROTOCOL.md).
"""

from __future__ import annotations

import math

import numpy as np

from .config import ServoConfig


def servo_arrays(servos: tuple[ServoConfig, ...]) -> dict[str, np.ndarray]:
    """Per-servo calibration as (3,) float arrays, for vectorised conversion in the hot loop."""
    names = ("min_pulse_us", "max_pulse_us", "center_pulse_us", "us_per_deg", "direction",
             "zero_offset_deg", "max_speed_deg_s")
    return {n: np.array([float(getattr(s, n)) for s in servos]) for n in names}


def angle_to_pulse_us(q_rad: np.ndarray, cal: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Joint angles (rad, (3,)) -> (pulse widths in us clamped to the servo range, at-limit flags)."""
    raw = cal["center_pulse_us"] + cal["direction"] * (np.degrees(q_rad) - cal["zero_offset_deg"]) \
        * cal["us_per_deg"]
    pulse = np.clip(raw, cal["min_pulse_us"], cal["max_pulse_us"])
    return pulse, pulse != raw


def pulse_us_to_angle(pulse_us: np.ndarray, cal: dict[str, np.ndarray]) -> np.ndarray:
    """Pulse widths (us, (3,)) -> joint angles (rad). Inverse of angle_to_pulse_us inside the range."""
    deg = cal["zero_offset_deg"] + (np.asarray(pulse_us, float) - cal["center_pulse_us"]) \
        / (cal["direction"] * cal["us_per_deg"])
    return np.radians(deg)


def joint_range_rad(servo: ServoConfig) -> tuple[float, float]:
    """Joint angles (rad) the servo's pulse range can reach, as (low, high)."""
    a = servo.zero_offset_deg + (servo.min_pulse_us - servo.center_pulse_us) / (servo.direction * servo.us_per_deg)
    b = servo.zero_offset_deg + (servo.max_pulse_us - servo.center_pulse_us) / (servo.direction * servo.us_per_deg)
    return math.radians(min(a, b)), math.radians(max(a, b))
