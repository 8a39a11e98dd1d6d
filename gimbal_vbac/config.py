"""Typed configuration: one schema, one loader, one place for every tunable.

Every option is a field of a frozen dataclass below, declared with :func:`opt`, which records
its unit, its allowed range or choices and a one-line description. The loader walks the
dataclasses, so validation, the effective-config dump and the reference in docs/config.md
all come from the same declarations and cannot drift apart (a test regenerates the reference
and compares it with the committed file).

Errors are collected, not raised at the first one: a user fixing a config file wants to see
every mistake at once. Each error is one line naming the file, the dotted key path and what
was expected, e.g. ``configs/x.yaml: control.gain.lambda0: expected a number > 0, got 'fast'``.

Relative paths in the file (calibration file, sim scene, ...) are resolved against the
directory of the config file, so a config works from whatever directory the process starts.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import stat
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import yaml

from .vocabulary import FOLLOW_AXES, LAWS, MODES, MOTION_PROFILES

__all__ = [
    "Config",
    "ConfigError",
    "load_config",
    "parse_config",
    "config_to_dict",
    "render_reference",
    "replace_in",
    "DEFAULT_CONFIG",
    "SIM_CONFIG",
    "DATA_ROOT",
    "GAIN_PER_FRAME_MAX",
    "gain_limit_per_s",
]


def _data_root() -> Path:
    """The folder holding configs/ and calib/: the repository's top in a checkout (an editable
    install, or PYTHONPATH), else the copies setup.py builds into the package (gimbal_vbac/data/,
    same layout, so each config's relative ``../calib/...`` holds in both)."""
    package = Path(__file__).resolve().parent
    checkout = package.parent
    if (checkout / "pyproject.toml").is_file() and (checkout / "configs" / "default.yaml").is_file():
        return checkout
    return package / "data"


DATA_ROOT = _data_root()
DEFAULT_CONFIG = DATA_ROOT / "configs" / "default.yaml"
SIM_CONFIG = DATA_ROOT / "configs" / "sim.yaml"

# Largest fraction of the image error the proportional law may correct in one frame:
# lambda0 * dt = lambda0 / camera.fps <= 0.25. With d frames between exposure and the servos
# acting on the correction, e[k+1] = e[k] - lambda dt e[k-d] is stable only for
# lambda dt < 2 sin(pi / (2 (2d + 1))): 0.62 for d = 2, 0.45 for d = 3 (this loop: camera
# latency, processing, actuation and servo lag, ~55 ms = 2.5 frames at 45 Hz). 0.25 keeps a
# margin of 1.8 on that limit (docs/ui.md, "Gain limits"); at 45 Hz lambda0 <= 11.25 1/s.
GAIN_PER_FRAME_MAX = 0.25


def gain_limit_per_s(fps_hz: float) -> float:
    """The largest lambda0 (1/s) that keeps the loop stable at ``fps_hz`` frames per second."""
    return GAIN_PER_FRAME_MAX * float(fps_hz)


class ConfigError(Exception):
    """One or more configuration errors; ``errors`` holds one line each."""

    def __init__(self, errors: list[str]):
        self.errors = list(errors)
        super().__init__("\n".join(self.errors))


def opt(
    default: Any = dataclasses.MISSING,
    doc: str = "",
    *,
    unit: str = "",
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    choices: tuple | None = None,
    path: bool = False,
    must_exist: bool = False,
    length: int | None = None,
) -> Any:
    """Declare a config option with its unit, range and description.

    ``path``: a filesystem path, resolved against the config file's directory;
    ``must_exist``: the path must exist at load time; ``length``: fixed length of a tuple.
    Tuple/list defaults are stored as tuples (the dataclasses are frozen and hashable).
    """
    meta = dict(doc=doc, unit=unit, gt=gt, ge=ge, lt=lt, le=le, choices=choices,
                path=path, must_exist=must_exist, length=length)
    if default is dataclasses.MISSING:
        return field(metadata=meta)
    if isinstance(default, (list, tuple)):
        value = tuple(default)
        return field(default_factory=lambda: value, metadata=meta)
    if dataclasses.is_dataclass(default) and isinstance(default, type):
        return field(default_factory=default, metadata=meta)
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------------------------
# Schema
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraConfig:
    """Frame source: the V4L2 camera on the board, a replayed recording, or the simulator."""

    source: str = opt("v4l2", "Frame source.", choices=("v4l2", "replay", "sim"))
    device: str = opt("/dev/gimbal-camera", "V4L2 device path, or its index as a string ('0').")
    width: int = opt(640, "Capture width.", unit="px", ge=16, le=8192)
    height: int = opt(480, "Capture height.", unit="px", ge=16, le=8192)
    fps: float = opt(45.0, "Capture frame rate asked of the driver (and of the simulated camera).",
                     unit="Hz", gt=0, le=1000)
    pixel_format: str = opt("GREY", "V4L2 FOURCC.", choices=("GREY", "Y800", "YUYV", "MJPG"))
    auto_exposure: str = opt("keep", "Exposure mode (V4L2 exposure_auto): 'keep' leaves the "
                                     "driver's setting alone (as v4l2-ctl left it), 'manual' "
                                     "uses exposure_us, 'aperture_priority' is the UVC auto "
                                     "exposure.", choices=("keep", "manual", "aperture_priority"))
    exposure_us: Optional[float] = opt(None, "Exposure time with auto_exposure 'manual' (V4L2 "
                                             "exposure_absolute, 100 us units); null leaves it "
                                             "alone.", unit="us", gt=0, le=1e6)
    gain: Optional[float] = opt(None, "Sensor gain (V4L2 gain, in the driver's own units: see "
                                      "v4l2-ctl -l); null leaves it alone.", ge=0, le=1e6)
    constant_frame_rate: Optional[bool] = opt(None, "true: auto exposure may not lengthen the "
                                                    "frame period (V4L2 exposure_auto_priority "
                                                    "0), false: it may (1); null leaves it "
                                                    "alone.")
    power_line_hz: Optional[int] = opt(None, "Anti-flicker filter for the mains frequency (V4L2 "
                                             "power_line_frequency): 50, 60, or 0 = off; null "
                                             "leaves it alone.", unit="Hz", choices=(0, 50, 60))
    replay_path: Optional[str] = opt(None, "Video file or image folder for source 'replay'.",
                                     path=True)
    replay_realtime: bool = opt(False, "Replay paced at the video's rate (camera.fps for image "
                                       "folders), dropping frames the loop misses, like a camera; "
                                       "false hands out every frame as fast as it is read, "
                                       "stamped index / fps.")
    reopen_backoff_min_s: float = opt(0.5, "First wait before reopening a vanished device.",
                                      unit="s", gt=0, le=60)
    reopen_backoff_max_s: float = opt(5.0, "Longest wait between reopen attempts.",
                                      unit="s", gt=0, le=600)


@dataclass(frozen=True)
class CalibrationConfig:
    """Camera intrinsics; the file is OpenCV FileStorage YAML or ROS camera_info YAML."""

    file: str = opt(doc="Calibration file (OpenCV FileStorage or ROS camera_info YAML).",
                    path=True, must_exist=True)


@dataclass(frozen=True)
class ProcessingConfig:
    """Size the frames are tracked at; K is scaled from the calibration size to this."""

    width: int = opt(320, "Processing width.", unit="px", ge=16, le=8192)
    height: int = opt(240, "Processing height.", unit="px", ge=16, le=8192)
    downsample: str = opt("auto", "Capture -> processing resampler: 'auto' (cv2.pyrDown, a 5x5 "
                                  "Gaussian, for an exact half, else cv2.resize INTER_AREA) or "
                                  "'area' (INTER_AREA always: a 2x2 mean for a half, 0.04 ms "
                                  "faster at 640x480, less accurate, docs/vision.md).",
                          choices=("auto", "area"))


@dataclass(frozen=True)
class DetectorConfig:
    """Corner detector (Shi-Tomasi or Harris) run in a centre region of the processed frame."""

    method: str = opt("shi-tomasi", "Corner score.", choices=("shi-tomasi", "harris"))
    harris_k: float = opt(0.04, "Harris free parameter k (method 'harris' only).", gt=0, lt=1)
    max_corners: int = opt(100, "Most corners kept per detection.", ge=1, le=5000)
    quality_level: float = opt(0.01, "Minimum corner score as a fraction of the best one.",
                               gt=0, le=1)
    min_distance_px: float = opt(8.0, "Minimum distance between corners.", unit="px", ge=0, le=1000)
    block_size: int = opt(7, "Neighbourhood for the corner score.", unit="px", ge=2, le=63)
    region: float = opt(0.6, "Centre detection region as a fraction of the processed width and "
                             "height.", ge=0.05, le=1.0)
    region_px: Optional[int] = opt(None, "Centre region side in pixels; overrides 'region' when set.",
                                   unit="px", ge=8, le=8192)
    mask_file: Optional[str] = opt(None, "Greyscale mask image (non-zero = allowed); overrides "
                                         "the centre region.", path=True, must_exist=True)
    subpix: bool = opt(True, "Refine corners to sub-pixel accuracy (cv2.cornerSubPix).")
    subpix_window_px: int = opt(5, "Half-size of the sub-pixel search window.", unit="px",
                                ge=1, le=31)
    grid: tuple[int, int] = opt((4, 4), "Buckets (columns, rows) over the region for an even "
                                        "spread of corners.", ge=1, le=64, length=2)
    min_acquire: int = opt(8, "Corners needed in the region to lock (ACQUIRE -> HOLD).",
                           ge=3, le=5000)


@dataclass(frozen=True)
class TrackerConfig:
    """Pyramidal Lucas-Kanade with forward-backward check and a RANSAC homography."""

    window_px: int = opt(9, "LK window side in processing pixels (9 at 320x240 covers 18 capture "
                            "pixels; the patch refinement, not LK, sets the final accuracy).",
                         unit="px", ge=5, le=101)
    pyramid_levels: int = opt(3, "LK pyramid levels above the base image of the full search (3 "
                                 "with a 9 px window: ~60 px, ~12 deg, per frame at 320x240).",
                              ge=0, le=8)
    predict: bool = opt(True, "Start LK where the last frame's image motion carries each feature, "
                              "on predicted_levels levels; tracks lost there are searched again "
                              "on pyramid_levels.")
    predicted_levels: int = opt(0, "LK pyramid levels of the predicted pass (0: the base image, "
                                   "+-4 px around the prediction with a 9 px window).",
                                ge=0, le=8)
    max_iterations: int = opt(10, "LK iterations per level.", ge=1, le=1000)
    epsilon: float = opt(0.1, "LK convergence threshold (the refinement sets the final accuracy; "
                              "with refine_patch_px 0 use ~0.03).", unit="px", gt=0, le=10)
    fb_threshold_px: float = opt(1.0, "Forward-backward error above which a track is dropped.",
                                 unit="px", gt=0, le=100)
    ransac_threshold_px: float = opt(2.0, "RANSAC threshold for the LK tracks: of the frame-to-frame "
                                          "similarity that shapes the refinement patches, and of "
                                          "the homography when refinement is off.", unit="px",
                                     gt=0, le=100)
    min_features: int = opt(6, "Below this many inliers the controller goes to RECOVER.",
                            ge=4, le=5000)
    redetect_below: int = opt(40, "Replenish features when fewer than this are tracked.",
                              ge=4, le=5000)
    refine_patch_px: int = opt(11, "Side of the birth patch each feature is refined against every "
                                  "frame (drift-free sub-pixel positions); 0 turns refinement off.",
                               unit="px", ge=0, le=31)
    refine_iterations: int = opt(1, "Gauss-Newton steps of the patch refinement per frame.",
                                 ge=1, le=20)
    refine_threshold_px: float = opt(1.0, "RANSAC threshold of the frame's homography, fitted to the "
                                          "refined positions: features off it by more are "
                                          "outliers.", unit="px", gt=0, le=100)
    probation_frames: int = opt(5, "Frames a replenished feature is tracked and checked against "
                                   "the homography before it helps estimate it.", ge=0, le=1000)
    min_ncc: float = opt(0.7, "Normalized cross-correlation with the birth patch below which a "
                              "feature is dropped (refinement on).", ge=-1, le=1)


@dataclass(frozen=True)
class GainConfig:
    """Adaptive gain as ViSP's vpAdaptiveGain; constant when lambda0 == lambda_inf."""

    lambda0: float = opt(6.0, "Gain at zero error (the largest the gain gets); at most "
                              "0.25 * camera.fps (11.25 at 45 Hz): a quarter of the error "
                              "corrected per frame, for stability with the loop's latency "
                              "(docs/ui.md).", unit="1/s", gt=0, le=1000)
    lambda_inf: float = opt(3.0, "Gain for very large error.", unit="1/s", gt=0, le=1000)
    slope: float = opt(40.0, "Slope of the gain at zero error, per unit of ||e||inf "
                             "(normalized image coordinates).", unit="1/s", ge=0, le=1e6)


@dataclass(frozen=True)
class FeedForwardConfig:
    """Disturbance feed-forward: compensate the image motion not caused by our joints."""

    filter_hz: float = opt(5.0, "Bandwidth of the disturbance estimator: a least-squares "
                                "quadratic over the last 1/(2 filter_hz) s of q* samples.",
                           unit="Hz", gt=0, le=1000)
    latency_compensation: bool = opt(True, "Predict the error at the time the command takes "
                                           "effect, from the measured pipeline latency.")
    camera_latency_s: float = opt(0.022, "Exposure to capture-timestamp delay of the camera "
                                         "(about one frame for USB UVC cameras).", unit="s",
                                  ge=0, le=1)
    actuation_delay_s: float = opt(0.010, "Serial write to the firmware using the setpoint "
                                          "(on average half a servo period + 1 ms: 0.011 at "
                                          "50 Hz, 0.0025 at 333 Hz, serial.servos_frame_hz).",
                                   unit="s",
                                   ge=0, le=1)
    transport_delay_s: float = opt(0.0005, "Serial write to firmware receipt (USB CDC), used "
                                           "once the firmware clock is synchronised.", unit="s",
                                   ge=0, le=0.1)
    servo_lag_s: float = opt(0.02, "First-order lag of the servos, led by the feed-forward.",
                             unit="s", ge=0, le=1)
    write_margin_s: float = opt(0.0015, "Once the firmware clock is synchronised, a setpoint "
                                        "that would reach the firmware within this long of "
                                        "the instant it computes a pulse waits until this "
                                        "long after it, so the host knows which pulse it "
                                        "makes (docs/control.md, 'Where the servos are'); "
                                        "0 = write at once.", unit="s", ge=0, le=0.005)
    estimate_timing: bool = opt(True, "Estimate the camera latency and the servo lag online "
                                      "from the tracking residual, starting from the values "
                                      "above (docs/control.md).")
    hand_predictor: bool = opt(True, "At the full prediction level, predict the hand's "
                                     "motion with linear predictors learned online where "
                                     "they have been more accurate than the quadratic "
                                     "extrapolation (docs/control.md, 'Predicting the "
                                     "hand').")
    guard: bool = opt(True, "Choose the prediction level by the image error it measurably "
                            "leaves: start at the rate level, try the full one while the "
                            "timing estimate confirms the model, step down (for good) when "
                            "the error diverges; false = always the full level "
                            "(docs/control.md, Robustness).")
    servo_natural_hz: Optional[float] = opt(None, "Second-order servo response in the host's "
                                                  "model: natural frequency (with "
                                                  "servo_damping); null = the first-order "
                                                  "servo_lag_s.", unit="Hz", gt=0, le=200)
    servo_damping: float = opt(0.75, "Damping ratio of the second-order servo model.", gt=0,
                               le=5)
    correction_gain: float = opt(40.0, "Rate at which the gap between the setpoint and the "
                                       "predicted disturbance-cancelling pose is closed "
                                       "(the P law's lambda is not used by this law). 40: "
                                       "no plant of the box worse than the P law; 60 was "
                                       "0.34 deg on the nominal plant but lost the view on "
                                       "3 of 11 box plants (docs/control.md, Robustness).",
                                 unit="1/s", gt=0, le=10000)


@dataclass(frozen=True)
class PidConfig:
    """Pan/tilt PID on the feature centroid (law 'pid', the hobby-tracker baseline; no roll)."""

    kp: float = opt(6.0, "Proportional gain on the centroid error.", unit="1/s", ge=0, le=1000)
    ki: float = opt(4.0, "Integral gain.", unit="1/s^2", ge=0, le=1000)
    kd: float = opt(0.05, "Derivative gain.", ge=0, le=100)


@dataclass(frozen=True)
class FollowConfig:
    """Pan-follow (control.mode follow), per axis: hold the view or follow the hand slowly.

    docs/modes.md, "Pan-follow"."""

    yaw: str = opt("follow", "Yaw (joint q1): follow the hand's slow motion, or hold the view.",
                   choices=FOLLOW_AXES)
    pitch: str = opt("hold", "Pitch (joint q2).", choices=FOLLOW_AXES)
    roll: str = opt("hold", "Roll (joint q3).", choices=FOLLOW_AXES)
    deadband_deg: float = opt(2.0, "Joint offset from the follow centre the hand may take before "
                                   "the view follows (a soft deadband: the follow rate starts "
                                   "from zero at its edge).", unit="deg", ge=0, le=45)
    time_constant_s: float = opt(0.5, "Time constant of the follow beyond the deadband: a hand "
                                      "turning at a steady rate is followed this much later.",
                                 unit="s", ge=0.05, le=30)


@dataclass(frozen=True)
class ControlConfig:
    """Image-based visual servoing in joint space: q_dot = -lambda (L cVe eJe)^+ e."""

    auto_lock: bool = opt(True, "Lock on the view by itself at start and after homing "
                                "(ACQUIRE); false waits for a Hold command in IDLE.")
    law: str = opt("feedforward", "Control law: the thesis's proportional IBVS, ours with "
                                   "disturbance feed-forward, or a pan/tilt PID baseline.",
                   choices=LAWS)
    interaction: str = opt("mean", "Where the interaction matrix is evaluated.",
                           choices=("current", "desired", "mean"))
    gain: GainConfig = opt(GainConfig, "Adaptive gain.")
    depth_m: float = opt(2.0, "Depth estimate Z of the scene points.", unit="m", gt=0, le=1e6)
    damping: float = opt(0.01, "Damping of the singularity-robust pseudo-inverse.", ge=0, le=10)
    feedforward: FeedForwardConfig = opt(FeedForwardConfig, "Disturbance feed-forward.")
    pid: PidConfig = opt(PidConfig, "Pan/tilt PID baseline.")
    recover_timeout_s: float = opt(2.0, "RECOVER that has not re-locked within this re-acquires "
                                         "a new reference at the current view (counted as a "
                                         "re-acquisition).", unit="s", gt=0, le=600)
    resume_speed_deg_s: float = opt(60.0, "After any fault the setpoints approach the law's from "
                                          "the servos' held pose at most this fast.",
                                    unit="deg/s", gt=0, le=5000)
    mode: str = opt("hold", "Control mode: hold the locked view (the law above), keep a target "
                            "centred, slew to a saved view, or direct DCT visual servoing "
                            "(modes.*, docs/modes.md); follow: hold with the axes of "
                            "control.follow following the hand.", choices=MODES)
    follow: FollowConfig = opt(FollowConfig, "Pan-follow: which axes follow the hand.")
    plant_file: Optional[str] = opt(None, "Plant file written by `gimbal-vbac identify` "
                                          "(docs/identify.md): `run` and `sim` take the law's "
                                          "model of the loop from it (feedforward.camera_latency_s, "
                                          "actuation_delay_s, transport_delay_s, servo_lag_s, "
                                          "servo_natural_hz, servo_damping), and the online "
                                          "estimate is compared with it; null = those keys.",
                                    path=True, must_exist=True)


@dataclass(frozen=True)
class CentreConfig:
    """Target centring: PI law on the target centroid, on pan and tilt (docs/modes.md)."""

    gain: float = opt(20.0, "Proportional gain lambda on the centroid error (eq. 13 of the "
                            "pan/tilt paper; docs/modes.md: 30 starts to ring, 40 is "
                            "unstable with the sim's latency).", unit="1/s", gt=0, le=1000)
    integral_gain: float = opt(40.0, "Gain mu on the time integral of the centroid error; it "
                                    "removes the lag w/lambda behind a base turning at rate w. "
                                    "0 = proportional only.", unit="1/s^2", ge=0, le=10000)
    integral_limit: float = opt(1.0, "Largest magnitude of the integral term mu * int(e) dt, an "
                                     "image-plane rate (anti-windup; 1.0 is about 57 deg/s).",
                                unit="1/s", gt=0, le=100)
    point_px: Optional[tuple[float, float]] = opt(None, "Image point the target is held at, in "
                                                        "capture pixels; null = the principal "
                                                        "point (optical axis).", unit="px",
                                                  ge=-10000, le=10000, length=2)
    roll: str = opt("hold", "Roll joint: 'hold' keeps the view's roll (about the target's line "
                            "of sight) as the hold law does, from the tracked view, while pan "
                            "and tilt centre (needs a locked reference; else 'level'); 'level' "
                            "drives q3 to its home angle (camera x axis parallel to the base: "
                            "horizon level for a level base); 'free' leaves q3 where it is.",
                    choices=("hold", "level", "free"))
    roll_gain: float = opt(3.0, "Rate at which q3 is driven to home with roll 'level'.",
                           unit="1/s", gt=0, le=1000)
    max_rate_deg_s: float = opt(180.0, "Joint rate limit of the centring law (the servo limit "
                                       "applies too).", unit="deg/s", gt=0, le=5000)
    min_points: int = opt(3, "Target features needed to see the target; fewer: lost.",
                          ge=1, le=1000)
    max_points: int = opt(40, "Most features followed as the target (new ones inside the "
                              "target region are adopted up to this).", ge=1, le=5000)
    reacquire_ncc: float = opt(0.7, "Template match score (normalized cross-correlation) at "
                                    "which a lost target is found again.", gt=0, le=1)
    lost_hold_s: float = opt(0.5, "Time the gimbal holds still after losing the target before "
                                  "it searches.", unit="s", ge=0, le=3600)
    search: str = opt("hold", "Search when the target is lost: keep holding, return to the "
                              "direction it was last seen in, or sweep pan around that direction.",
                      choices=("hold", "last_known", "sweep"))
    search_rate_deg_s: float = opt(20.0, "Joint rate of the search moves.", unit="deg/s", gt=0,
                                   le=1000)
    sweep_amplitude_deg: float = opt(30.0, "Half-width of the pan sweep around the last known "
                                           "direction.", unit="deg", gt=0, le=180)


@dataclass(frozen=True)
class SlewConfig:
    """Slew to a saved view: joint pointing, then a planned geodesic tracked in the image."""

    max_rate_deg_s: float = opt(60.0, "Peak angular rate of a planned slew (camera rotation; "
                                      "joint rate for the pointing move).", unit="deg/s", gt=0,
                                le=2000)
    max_accel_deg_s2: float = opt(120.0, "Peak angular acceleration of a planned slew.",
                                  unit="deg/s^2", gt=0, le=100000)
    min_duration_s: float = opt(0.3, "Shortest planned slew.", unit="s", gt=0, le=60)
    gain: float = opt(8.0, "Feedback gain lambda on the error to the planned features s*(t).",
                      unit="1/s", gt=0, le=1000)
    lead_s: float = opt(0.045, "Feed-forward lead: camera latency + actuation delay + servo lag "
                               "(the planned motion is commanded this much ahead of the frame's "
                               "exposure time).", unit="s", ge=0, le=1)
    point_first: bool = opt(True, "Point by joint angles toward the saved view before matching; "
                                  "false points by joints only when the saved image is not found "
                                  "in the current one.")
    point_min_deg: float = opt(0.5, "Joint moves smaller than this are skipped.", unit="deg",
                               ge=0, le=180)
    settle_s: float = opt(0.05, "Wait after a planned move before the view is matched again "
                                "(what the lead does not cover of latency and servo lag).",
                          unit="s", ge=0, le=10)
    refine_at: float = opt(0.8, "Fraction of the planned rotation at which the saved view is "
                                "matched again and the rest of the path re-planned (the first "
                                "match ignores the parallax of the wrist offset); 0 = never.",
                           ge=0, lt=1)
    done_tolerance_deg: float = opt(0.08, "Slew done when the matched rotation to the saved view "
                                          "is below this after the planned time (the servos' "
                                          "0.5 us pulse quantum is 0.05 deg per joint).",
                                    unit="deg", gt=0, le=10)
    max_corrections: int = opt(2, "Short corrective slews after the planned one before giving up.",
                               ge=0, le=100)
    match_attempts: int = opt(15, "Frames in a row the saved view may fail to match before the "
                                  "slew fails.", ge=1, le=10000)
    min_features: int = opt(4, "Tracked features needed for image feedback; fewer: the plan is "
                               "followed open loop (feed-forward only).", ge=3, le=5000)


@dataclass(frozen=True)
class ViewsConfig:
    """Saved views: joint angles, a downsampled reference image and its features."""

    directory: str = opt("/var/lib/gimbal-vbac/views", "Directory of the saved view files "
                                                        "(NAME.npz).", path=True)
    image_width: int = opt(320, "Width of the stored reference image (the capture frame is "
                                "downsampled to it).", unit="px", ge=32, le=8192)
    image_height: int = opt(240, "Height of the stored reference image.", unit="px", ge=24,
                            le=8192)
    orb_features: int = opt(1000, "ORB keypoints detected per image for matching.", ge=50,
                            le=20000)
    corners: int = opt(200, "Shi-Tomasi corners stored per view; tracked by LK from the saved "
                            "image to refine a match.", ge=0, le=5000)
    match_ratio: float = opt(0.8, "Lowe ratio test of the ORB matches (best / second best "
                                  "Hamming distance).", gt=0, le=1)
    min_inliers: int = opt(20, "Homography inliers needed to accept a match.", ge=8, le=10000)
    ransac_threshold_px: float = opt(2.0, "RANSAC reprojection threshold, in stored-image pixels.",
                                     unit="px", gt=0, le=100)
    max_zoom_error: float = opt(0.05, "Largest |scale - 1| of the rotation+zoom fit of a match "
                                      "(a rotating camera does not zoom).", gt=0, le=1)


@dataclass(frozen=True)
class DctConfig:
    """Direct visual servoing on low-frequency DCT coefficients of a small image."""

    width: int = opt(64, "Width of the low-resolution image (cv2.resize INTER_AREA).",
                     unit="px", ge=8, le=1024)
    height: int = opt(48, "Height of the low-resolution image.", unit="px", ge=8, le=1024)
    coefficients: int = opt(50, "K: DCT-II coefficients used as features, in zig-zag order.",
                            ge=6, le=4096)
    interaction: str = opt("desired", "Image the photometric interaction matrix is computed "
                                      "from (desired: once, at the reference).",
                           choices=("current", "desired", "mean"))
    gain: float = opt(5.0, "Gain lambda of the Levenberg-Marquardt-like law (eq. 20).",
                      unit="1/s", gt=0, le=1000)
    mu: float = opt(0.01, "Initial Levenberg-Marquardt weight mu of diag(H).", ge=0, le=1000)
    mu_decay: float = opt(0.99, "Factor applied to mu at every iteration.", gt=0, le=1)
    depth_m: Optional[float] = opt(None, "Depth of the scene for the translational columns; "
                                         "null = control.depth_m.", unit="m", gt=0, le=1e6)
    max_rate_deg_s: float = opt(90.0, "Joint rate limit of the DCT law.", unit="deg/s", gt=0,
                                le=5000)
    converged_deg: float = opt(0.1, "Converged when the Gauss-Newton estimate of the remaining "
                                    "rotation is below this (the servos' pulse quantum is "
                                    "0.05 deg per joint).", unit="deg", gt=0, le=10)
    lost_deg: float = opt(2.0, "After convergence, an estimate of the remaining rotation above "
                               "this for lost_frames frames in a row means the base moves faster "
                               "than DCT servoing can follow: the mode says so (phase 'lost', "
                               "report dct_lost_s) and servos at gain without prediction until "
                               "the estimate is back below half of it.", unit="deg", gt=0, le=90)
    lost_frames: int = opt(5, "Frames in a row over lost_deg before the servoing is lost.",
                           ge=1, le=10000)


@dataclass(frozen=True)
class ModesConfig:
    """Options of the control modes (control.mode); docs/modes.md."""

    correction_gain: float = opt(60.0, "Rate at which a mode's setpoint closes the gap to its "
                                       "plan plus the predicted disturbance (the hold law's is "
                                       "control.feedforward.correction_gain). 60: a 40 deg "
                                       "slew on the handheld base arrives with its plan "
                                       "(40: 13 % late).", unit="1/s", gt=0, le=10000)
    centre: CentreConfig = opt(CentreConfig, "Target centring.")
    slew: SlewConfig = opt(SlewConfig, "Planned slews to saved views.")
    views: ViewsConfig = opt(ViewsConfig, "Saved views.")
    dct: DctConfig = opt(DctConfig, "Direct DCT visual servoing.")


@dataclass(frozen=True)
class CameraMountConfig:
    """Fixed pose of the camera frame c in the end-effector frame e (cMe)."""

    rpy_deg: tuple[float, float, float] = opt((90.0, 0.0, 0.0), "Rotation c<-e as intrinsic z-y-x "
                                              "(yaw, pitch, roll); (90, 0, 0) makes the image upright "
                                              "at home (image x right, y down).", unit="deg",
                                              ge=-360, le=360, length=3)
    translation_m: tuple[float, float, float] = opt((0.0, 0.0, 0.0), "Origin of e in c.", unit="m",
                                                    ge=-1, le=1, length=3)


@dataclass(frozen=True)
class KinematicsConfig:
    """Yaw-pitch-roll wrist, DH parameters of docs/control.md (0Re = Rz(q1) Ry(q2) Rz(q3))."""

    wrist_offset_m: float = opt(0.03, "L: wrist centre to end-effector frame.", unit="m",
                                ge=0, le=1)
    camera_mount: CameraMountConfig = opt(CameraMountConfig, "Camera pose on the end effector (cMe).")
    joint_lower_deg: tuple[float, float, float] = opt((-90.0, 15.0, -90.0), "Lower joint limits "
                                                      "(q1, q2, q3).", unit="deg", ge=-180, le=180,
                                                      length=3)
    joint_upper_deg: tuple[float, float, float] = opt((90.0, 165.0, 90.0), "Upper joint limits.",
                                                      unit="deg", ge=-180, le=180, length=3)
    home_deg: tuple[float, float, float] = opt((0.0, 90.0, 0.0), "Home pose; q2 = 90 deg is the "
                                               "camera horizontal, far from the q2 = 0 singularity.",
                                               unit="deg", ge=-180, le=180, length=3)


@dataclass(frozen=True)
class ServoConfig:
    """One hobby servo: pulse = center + direction * (q - zero_offset) * us_per_deg."""

    name: str = opt("servo", "Label for logs and the UI.")
    min_pulse_us: float = opt(600.0, "Shortest pulse the servo accepts.", unit="us", ge=400, le=2600)
    max_pulse_us: float = opt(2400.0, "Longest pulse the servo accepts.", unit="us", ge=400, le=2600)
    center_pulse_us: float = opt(1500.0, "Pulse at the zero-offset angle.", unit="us", ge=400, le=2600)
    us_per_deg: float = opt(10.0, "Pulse change per degree of joint rotation.", unit="us/deg",
                            gt=0, le=100)
    direction: int = opt(1, "+1 or -1: sign of pulse change for a positive joint rotation.",
                         choices=(1, -1))
    zero_offset_deg: float = opt(0.0, "Joint angle at the centre pulse.", unit="deg", ge=-180, le=180)
    max_speed_deg_s: float = opt(600.0, "Speed limit (0.1 s/60 deg servos reach 600 deg/s).",
                                 unit="deg/s", gt=0, le=5000)


def _default_servos() -> tuple[ServoConfig, ServoConfig, ServoConfig]:
    return (ServoConfig(name="yaw"), ServoConfig(name="pitch", zero_offset_deg=90.0),
            ServoConfig(name="roll"))


@dataclass(frozen=True)
class SerialConfig:
    """Link to the Arduino Micro firmware (USB CDC), or a socket:// / pty peer."""

    port: str = opt("/dev/gimbal-arduino", "Serial device, pty path or socket://host:port URL.")
    baud: int = opt(115200, "Baud rate (ignored by USB CDC; 1200 is refused: it resets the 32U4 "
                            "into its bootloader).", unit="baud", ge=300, le=4000000)
    handshake_timeout_s: float = opt(2.0, "Time to wait for HELLO_REPLY.", unit="s", gt=0, le=60)
    heartbeat_interval_s: float = opt(0.1, "PING period when no setpoints are streamed.", unit="s",
                                      gt=0, le=10)
    status_interval_s: float = opt(0.5, "GET_STATUS poll period.", unit="s", gt=0, le=60)
    hold_ms: int = opt(250, "Host silence after which the firmware enters failsafe: it holds "
                            "position and latches the failsafe flag (stage 1).",
                       unit="ms", ge=20, le=60000)
    release_ms: int = opt(3000, "Host silence after which the firmware applies failsafe_action "
                                "(stage 2); at least hold_ms.", unit="ms", ge=20, le=60000)
    failsafe_action: str = opt("hold", "What the firmware does after release_ms of silence: "
                                       "'hold' stays, 'home' moves slowly (quarter speed) to "
                                       "the centre pulses, 'release' stops the pulses.",
                               choices=("hold", "home", "release"))
    servos_frame_hz: float = opt(50.0, "Servo pulse rate the firmware outputs, pushed at "
                                       "connect and saved with the calibration: 50 for "
                                       "analog servos, up to 333 for digital ones (the "
                                       "period is a whole number of ms: 333 -> 3 ms). A new "
                                       "setpoint reaches the servo after 1 ms to one period "
                                       "+ 1 ms.", unit="Hz", ge=50, le=334)
    reconnect_backoff_min_s: float = opt(0.5, "First wait before reopening a vanished port.",
                                         unit="s", gt=0, le=60)
    reconnect_backoff_max_s: float = opt(5.0, "Longest wait between reopen attempts.", unit="s",
                                         gt=0, le=600)


@dataclass(frozen=True)
class TelemetryConfig:
    """Local control socket and telemetry stream for the UI."""

    socket_path: str = opt("/run/gimbal-vbac/control.sock", "Unix socket path.")
    socket_mode: str = opt("0660", "Socket file mode (octal string).")
    group: Optional[str] = opt(None, "Group owning the socket; null keeps the process group.")
    max_rate_hz: float = opt(30.0, "Highest telemetry rate a client may subscribe to.", unit="Hz",
                             gt=0, le=1000)
    max_clients: int = opt(4, "Most simultaneous clients.", ge=1, le=64)
    tcp_port: int = opt(0, "Loopback TCP port for remote tools; 0 = no TCP listener.", ge=0,
                        le=65535)
    tcp_token: Optional[str] = opt(None, "Token a TCP client must present (required with tcp_port).")
    max_line_bytes: int = opt(65536, "Longest request line a client may send; longer lines get an "
                                     "error reply and are discarded.", unit="bytes", ge=1024,
                              le=16777216)
    client_buffer_bytes: int = opt(262144, "Unsent output after which a client that does not read "
                                           "is dropped (the controller never waits for a client).",
                                   unit="bytes", ge=4096, le=67108864)
    ui_refresh_hz: float = opt(10.0, "Redraw rate of the touchscreen UI, from telemetry snapshots.",
                               unit="Hz", gt=0, le=10)


@dataclass(frozen=True)
class MavlinkConfig:
    """MAVLink Gimbal Protocol v2 endpoint (docs/mavlink.md), off unless endpoint is set.

    Needs the optional extra ``mavlink`` (pymavlink)."""

    endpoint: Optional[str] = opt(None, "pymavlink connection string: 'udpout:127.0.0.1:14550' "
                                        "(send to a ground station), 'udpin:0.0.0.0:14555' "
                                        "(listen), 'tcp:host:port', or a serial port "
                                        "'/dev/ttyS1,57600'; null: no MAVLink.")
    system_id: int = opt(1, "Our MAVLink system id (the vehicle's, when on one).", ge=1, le=255)
    component_id: int = opt(154, "Our MAVLink component id (154 = MAV_COMP_ID_GIMBAL).",
                            ge=1, le=255)
    heartbeat_hz: float = opt(1.0, "HEARTBEAT rate.", unit="Hz", gt=0, le=10)
    status_hz: float = opt(5.0, "GIMBAL_MANAGER_STATUS rate.", unit="Hz", gt=0, le=50)
    attitude_hz: float = opt(10.0, "GIMBAL_DEVICE_ATTITUDE_STATUS rate.", unit="Hz", gt=0, le=100)


@dataclass(frozen=True)
class TouchTransformConfig:
    """Touchscreen to screen: applied to the normalized touch position in this order."""

    swap_xy: bool = opt(False, "Swap the touch axes (the panel's x runs along the screen's y).")
    flip_x: bool = opt(False, "Mirror left-right (after the swap).")
    flip_y: bool = opt(False, "Mirror top-bottom (after the swap).")
    rotate_deg: int = opt(0, "Rotate clockwise, as the display's rotate= option (after the "
                             "flips).", unit="deg", choices=(0, 90, 180, 270))


@dataclass(frozen=True)
class UiConfig:
    """The touchscreen UI on the Linux console: touch input read from /dev/input (evdev)."""

    touch: str = opt("auto", "Read the touchscreen with evdev: 'auto' on the Linux console "
                             "(TERM=linux, where the terminal reports no mouse), 'on' always, "
                             "'off' never.", choices=("auto", "on", "off"))
    touch_device: Optional[str] = opt(None, "Touchscreen: an event device path "
                                            "(/dev/input/by-path/...), or part of its name; "
                                            "null = the first device with absolute "
                                            "(multi)touch position, direct input first.")
    touch_transform: TouchTransformConfig = opt(TouchTransformConfig,
                                                "Axis swap, mirroring and rotation of touches.")
    touch_range: Optional[tuple[float, float, float, float]] = opt(
        None, "Raw touch values at the screen's edges: x_min, x_max, y_min, y_max in the "
              "panel's own axes (ascending; written by the tap-the-corners calibration); "
              "null = the range the device reports.", ge=-1e7, le=1e7, length=4)
    log_file: Optional[str] = opt(None, "Where the controller logs while the UI owns its "
                                        "terminal (run --tui, sim --realtime --tui) and no "
                                        "journal is attached; null = "
                                        "$XDG_STATE_HOME/gimbal-vbac/controller.log "
                                        "(~/.local/state/...).", path=True)


@dataclass(frozen=True)
class LoggingConfig:
    level: str = opt("INFO", "Log level.", choices=("DEBUG", "INFO", "WARNING", "ERROR"))


@dataclass(frozen=True)
class SimConfig:
    """Closed-loop simulator: scene, base motion, camera and servo models."""

    scene: Optional[str] = opt(None, "Scene image (PNG/JPEG, any size); null = built-in texture.",
                               path=True, must_exist=True)
    scene_distance_m: float = opt(2.0, "Distance of the textured plane from the wrist centre.",
                                  unit="m", gt=0, le=1000)
    profile: str = opt("handheld", "Base motion: still, steps, sine, handheld, or a CSV file "
                                   "(t_s,yaw_deg,pitch_deg,roll_deg).")
    seed: int = opt(1, "Seed of the handheld profile and of the sensor noise.", ge=0, le=2**32 - 1)
    duration_s: float = opt(10.0, "Simulated time.", unit="s", gt=0, le=86400)
    latency_frames: float = opt(1.0, "Exposure and transfer latency of the camera.",
                                unit="frames", ge=0, le=10)
    noise_sigma: float = opt(2.0, "Sensor noise standard deviation.", unit="grey levels",
                             ge=0, le=100)
    motion_blur: bool = opt(False, "Blur frames along the motion during the exposure.")
    servo_lag_s: float = opt(0.02, "First-order lag of the simulated servos.", unit="s", ge=0, le=1)
    servo_quantum_us: float = opt(0.5, "Pulse quantisation of the simulated servos.", unit="us",
                                  ge=0, le=100)
    servo_deadband_us: float = opt(0.5, "Deadband of the simulated servos: a new pulse within "
                                        "this of the pulse a servo is settling to does not "
                                        "move it (as hobby servos behave); 0 = none.",
                                   unit="us", ge=0, le=50)
    plant: str = opt("nominal", "The simulated plant: 'nominal' is the one the sim.* keys "
                                "describe; 'random' draws every servo and camera parameter from "
                                "the plant box (docs/simulator.md) with plant_seed, and the sim.* "
                                "plant keys are not used.", choices=("nominal", "random"))
    plant_seed: int = opt(0, "Seed of the random plant.", ge=0, le=2**32 - 1)
    servo_natural_hz: Optional[float] = opt(None, "Second-order servo response: natural "
                                                  "frequency (with servo_damping); null = the "
                                                  "first-order servo_lag_s.", unit="Hz",
                                            gt=0, le=200)
    servo_damping: float = opt(0.75, "Damping ratio of the second-order servo response.",
                               gt=0, le=5)
    servo_rate_deg_s: Optional[float] = opt(None, "True slew-rate limit of the servos; null = "
                                                  "each servo's max_speed_deg_s.", unit="deg/s",
                                            gt=0, le=5000)
    servo_backlash_deg: float = opt(0.0, "Total play between a servo's horn and what it moves.",
                                    unit="deg", ge=0, le=10)
    servo_dead_time_ms: float = opt(0.0, "A new pulse moves the servo this long after it starts.",
                                    unit="ms", ge=0, le=100)
    servo_scale_error: float = opt(0.0, "True us_per_deg of every servo relative to its "
                                        "config (0.1: 10 % more pulse per degree).",
                                   ge=-0.5, le=0.5)
    camera_jitter_ms: float = opt(0.0, "Standard deviation of the camera latency, frame to "
                                       "frame.", unit="ms", ge=0, le=20)
    frame_late_fraction: float = opt(0.0, "Fraction of frames delivered one frame period late.",
                                     ge=0, le=0.5)
    frame_drop_fraction: float = opt(0.0, "Fraction of frames lost (in bursts of 1-5).",
                                     ge=0, le=0.5)
    exposure_step: float = opt(0.0, "Largest relative brightness change of an auto-exposure "
                                    "step (about one step a second); 0 = constant exposure.",
                               ge=0, le=0.5)
    realtime: bool = opt(False, "Pace the simulation with the wall clock (for demos and the UI).")
    processing_ms: float = opt(1.5, "Processing time of a frame on the virtual clock (capture "
                                    "to serial write; the wall-clock time is not used, so runs "
                                    "are reproducible).", unit="ms", ge=0, le=100)


@dataclass(frozen=True)
class Config:
    """The whole configuration; see docs/config.md for every key."""

    calibration: CalibrationConfig = opt(doc="Camera calibration.")
    camera: CameraConfig = opt(CameraConfig, "Frame source.")
    processing: ProcessingConfig = opt(ProcessingConfig, "Processing size.")
    detector: DetectorConfig = opt(DetectorConfig, "Corner detector.")
    tracker: TrackerConfig = opt(TrackerConfig, "Feature tracker.")
    control: ControlConfig = opt(ControlConfig, "Control law.")
    modes: ModesConfig = opt(ModesConfig, "Control modes.")
    kinematics: KinematicsConfig = opt(KinematicsConfig, "Wrist kinematics.")
    servos: tuple[ServoConfig, ServoConfig, ServoConfig] = opt(
        _default_servos(), "The three servos (yaw q1, pitch q2, roll q3), in joint order.", length=3)
    serial: SerialConfig = opt(SerialConfig, "Serial link.")
    telemetry: TelemetryConfig = opt(TelemetryConfig, "Control socket and telemetry.")
    mavlink: MavlinkConfig = opt(MavlinkConfig, "MAVLink gimbal endpoint.")
    ui: UiConfig = opt(UiConfig, "Touchscreen UI.")
    logging: LoggingConfig = opt(LoggingConfig, "Logging.")
    sim: SimConfig = opt(SimConfig, "Simulator.")


# --------------------------------------------------------------------------------------------
# Loader
# --------------------------------------------------------------------------------------------

_INVALID = object()


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate keys (PyYAML silently keeps the last one)."""


def _construct_unique_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False):
    seen: dict = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            hash(key)
        except TypeError:
            raise yaml.constructor.ConstructorError(
                None, None, f"a {type(key).__name__} as a key; expected a name",
                key_node.start_mark) from None
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (first at line {seen[key] + 1})",
                key_node.start_mark)
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
                                 _construct_unique_mapping)

# Longest integer a YAML file may spell: every option fits in 20 digits; a longer one costs
# int() quadratic time (CPython refuses 4300+ digits with ValueError) and overflows float()
# from ~309 digits.
YAML_INT_MAX_DIGITS = 20


def construct_bounded_int(loader: yaml.SafeLoader, node: yaml.ScalarNode):
    """SafeLoader's int, refused (a YAML error at the number) beyond YAML_INT_MAX_DIGITS."""
    text = str(node.value).replace("_", "").lstrip("+-")
    digits = len(text[2:]) if text[:2].lower() in ("0x", "0o", "0b") else len(text)
    if digits > YAML_INT_MAX_DIGITS:
        raise yaml.constructor.ConstructorError(
            None, None, f"an integer of {digits} digits; expected at most "
                        f"{YAML_INT_MAX_DIGITS}", node.start_mark)
    return yaml.constructor.SafeConstructor.construct_yaml_int(loader, node)


_UniqueKeyLoader.add_constructor("tag:yaml.org,2002:int", construct_bounded_int)


def _fmt_num(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _expectation(kind: str, meta: dict) -> str:
    """'a number > 0', 'an integer in [1, 64]', 'one of ...' from a field's metadata."""
    if meta.get("choices"):
        return "one of " + ", ".join(repr(c) if isinstance(c, str) else str(c)
                                     for c in meta["choices"])
    lo = hi = None
    lo_s = hi_s = ""
    if meta.get("ge") is not None:
        lo, lo_s = meta["ge"], "["
    if meta.get("gt") is not None:
        lo, lo_s = meta["gt"], "("
    if meta.get("le") is not None:
        hi, hi_s = meta["le"], "]"
    if meta.get("lt") is not None:
        hi, hi_s = meta["lt"], ")"
    if lo is not None and hi is not None:
        return f"{kind} in {lo_s}{_fmt_num(lo)}, {_fmt_num(hi)}{hi_s}"
    if lo is not None:
        return f"{kind} {'>=' if lo_s == '[' else '>'} {_fmt_num(lo)}"
    if hi is not None:
        return f"{kind} {'<=' if hi_s == ']' else '<'} {_fmt_num(hi)}"
    return kind


def _in_range(x: float, meta: dict) -> bool:
    return not ((meta.get("ge") is not None and x < meta["ge"])
                or (meta.get("gt") is not None and x <= meta["gt"])
                or (meta.get("le") is not None and x > meta["le"])
                or (meta.get("lt") is not None and x >= meta["lt"]))


def _got(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    return repr(value)


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


class _Loader:
    def __init__(self, source: str, base_dir: Path):
        self.source = source
        self.base_dir = base_dir
        self.errors: list[str] = []

    def error(self, path: str, msg: str) -> None:
        self.errors.append(f"{self.source}: {path}: {msg}" if path else f"{self.source}: {msg}")

    def dataclass_value(self, cls: type, data: Any, path: str) -> Any:
        if not isinstance(data, dict):
            self.error(path or "(top level)", f"expected a mapping of {cls.__name__} keys, "
                                              f"got {_got(data)}")
            return _INVALID
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for key in data:
            if key not in fields:
                where = f"{path}.{key}" if path else str(key)
                close = difflib.get_close_matches(str(key), fields, n=1, cutoff=0.6)
                hint = f"; did you mean '{close[0]}'?" if close else \
                    f"; valid keys: {', '.join(fields)}"
                self.error(where, f"unknown key{hint}")
        kwargs = {}
        ok = True
        for name, f in fields.items():
            where = f"{path}.{name}" if path else name
            if name in data:
                value = self.value(hints[name], data[name], where, f.metadata, f)
            elif f.default is not dataclasses.MISSING:
                value = f.default
            elif f.default_factory is not dataclasses.MISSING:
                value = f.default_factory()
            else:
                self.error(where, "missing required key")
                value = _INVALID
            if value is _INVALID:
                ok = False
            else:
                kwargs[name] = value
        return cls(**kwargs) if ok else _INVALID

    def value(self, tp: Any, raw: Any, path: str, meta: dict, f: dataclasses.Field | None = None):
        tp, optional = _unwrap_optional(tp)
        if raw is None:
            if optional:
                return None
            self.error(path, f"expected {self._describe(tp, meta)}, got null")
            return _INVALID
        if dataclasses.is_dataclass(tp):
            # A partially given section overrides only the keys it names.
            return self.dataclass_value(tp, raw, path)
        if typing.get_origin(tp) is tuple:
            return self.tuple_value(tp, raw, path, meta, f)
        if tp is bool:
            if isinstance(raw, bool):
                return raw
            self.error(path, f"expected true or false, got {_got(raw)}")
            return _INVALID
        if tp is int:
            if isinstance(raw, bool) or not isinstance(raw, int):
                self.error(path, f"expected {_expectation('an integer', meta)}, got {_got(raw)}")
                return _INVALID
            return self.check_scalar(raw, path, meta, "an integer")
        if tp is float:
            if isinstance(raw, bool) or not isinstance(raw, (int, float)):
                self.error(path, f"expected {_expectation('a number', meta)}, got {_got(raw)}")
                return _INVALID
            try:
                x = float(raw)
            except OverflowError:               # an int beyond a double (parse_config's data)
                self.error(path, f"expected {_expectation('a number', meta)}, got an integer "
                                 f"too large for a number")
                return _INVALID
            if not math.isfinite(x):
                self.error(path, f"expected {_expectation('a finite number', meta)}, got {raw!r}")
                return _INVALID
            return self.check_scalar(x, path, meta, "a number")
        if tp is str:
            if not isinstance(raw, str):
                self.error(path, f"expected {_expectation('a string', meta)}, got {_got(raw)}")
                return _INVALID
            if meta.get("choices") and raw not in meta["choices"]:
                close = difflib.get_close_matches(raw, meta["choices"], n=1, cutoff=0.5)
                hint = f"; did you mean '{close[0]}'?" if close else ""
                self.error(path, f"expected {_expectation('', meta)}, got {raw!r}{hint}")
                return _INVALID
            if meta.get("path"):
                return self.path_value(raw, path, meta)
            return raw
        raise TypeError(f"config schema: unsupported type {tp!r} at {path}")  # programming error

    def check_scalar(self, x, path: str, meta: dict, kind: str):
        if meta.get("choices") and x not in meta["choices"]:
            self.error(path, f"expected {_expectation(kind, meta)}, got {_got(x)}")
            return _INVALID
        if not _in_range(x, meta):
            self.error(path, f"expected {_expectation(kind, meta)}, got {_got(x)}")
            return _INVALID
        return x

    def path_value(self, raw: str, path: str, meta: dict) -> str:
        p = Path(os.path.expanduser(raw))
        if not p.is_absolute():
            p = Path(os.path.normpath(self.base_dir / p))
        if meta.get("must_exist") and not p.exists():
            self.error(path, f"file not found: {raw!r} (looked for {p})")
            return _INVALID
        if meta.get("must_exist") and p.is_dir():   # every must_exist option names a file
            self.error(path, f"expected a file, got a directory: {raw!r}")
            return _INVALID
        return str(p)

    def tuple_value(self, tp, raw, path, meta, f):
        args = typing.get_args(tp)
        n = meta.get("length") or len(args)
        if not isinstance(raw, list) or len(raw) != n:
            self.error(path, f"expected a list of {n} {self._describe(args[0], meta, plural=True)}, "
                             f"got {_got(raw)}")
            return _INVALID
        elem_meta = dict(meta, length=None)
        # Convert every element (not stopping at the first bad one) so all errors are listed.
        out = [self.value(args[min(i, len(args) - 1)], item, f"{path}[{i}]", elem_meta)
               for i, item in enumerate(raw)]
        return _INVALID if any(v is _INVALID for v in out) else tuple(out)

    @staticmethod
    def _describe(tp, meta, plural: bool = False) -> str:
        tp, _ = _unwrap_optional(tp)
        if dataclasses.is_dataclass(tp):
            return f"{tp.__name__} mappings" if plural else f"a {tp.__name__} mapping"
        names = {int: ("an integer", "integers"), float: ("a number", "numbers"),
                 bool: ("true or false", "booleans"), str: ("a string", "strings")}
        single, many = names.get(tp, (str(tp), str(tp)))
        if plural:
            e = _expectation("", meta).strip()
            return f"{many}{' ' + e if e else ''}"
        return _expectation(single, meta)


def _check_kinematics(cfg: Config) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    k = cfg.kinematics
    for i in range(3):
        lo, hi, home = k.joint_lower_deg[i], k.joint_upper_deg[i], k.home_deg[i]
        if not lo < hi:
            out.append((f"kinematics.joint_upper_deg[{i}]",
                        f"expected a value > joint_lower_deg[{i}] = {lo:g}, got {hi:g}"))
        elif not lo <= home <= hi:
            out.append((f"kinematics.home_deg[{i}]",
                        f"expected a value within [{lo:g}, {hi:g}] (the joint limits), got {home:g}"))
    if k.joint_lower_deg[1] < 0 < k.joint_upper_deg[1] or k.joint_lower_deg[1] < 180 < k.joint_upper_deg[1]:
        out.append(("kinematics.joint_lower_deg[1]",
                    "expected the pitch range to exclude q2 = 0 and 180 deg (the wrist singularity)"))
    return out


def _check_servos(cfg: Config) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    for i, s in enumerate(cfg.servos):
        if not s.min_pulse_us < s.center_pulse_us < s.max_pulse_us:
            out.append((f"servos[{i}].center_pulse_us",
                        f"expected min_pulse_us < center_pulse_us < max_pulse_us, got "
                        f"{s.min_pulse_us:g} / {s.center_pulse_us:g} / {s.max_pulse_us:g}"))
    return out


def _check_control(cfg: Config) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    if cfg.control.plant_file:
        from .ident.plant_file import PlantFileError, load_plant_file   # (it uses this module)
        try:
            load_plant_file(cfg.control.plant_file)
        except PlantFileError as exc:
            out.extend(("control.plant_file", line) for line in exc.errors)
    g = cfg.control.gain
    if g.lambda_inf > g.lambda0:
        out.append(("control.gain.lambda_inf",
                    f"expected a value <= lambda0 = {g.lambda0:g}, got {g.lambda_inf:g}"))
    lam_max = gain_limit_per_s(cfg.camera.fps)
    if g.lambda0 > lam_max:
        out.append(("control.gain.lambda0",
                    f"expected a value <= {lam_max:g} (lambda0 / camera.fps <= "
                    f"{GAIN_PER_FRAME_MAX:g} at {cfg.camera.fps:g} Hz: more than a quarter of "
                    f"the error corrected per frame risks an unstable loop; docs/ui.md), "
                    f"got {g.lambda0:g}"))
    # the PID's P part closes the same delayed loop; checked where that law runs (the default
    # kp of 6 would refuse any config below 24 fps that does not use the PID at all)
    if cfg.control.law == "pid" and cfg.control.pid.kp > lam_max:
        out.append(("control.pid.kp",
                    f"expected a value <= {lam_max:g} (kp / camera.fps <= "
                    f"{GAIN_PER_FRAME_MAX:g} at {cfg.camera.fps:g} Hz, as lambda0; docs/ui.md), "
                    f"got {cfg.control.pid.kp:g}"))
    return out


def _check_serial(cfg: Config) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    if cfg.serial.baud == 1200:
        out.append(("serial.baud", "expected any rate but 1200 (1200 baud resets the ATmega32U4 "
                                   "into its bootloader), got 1200"))
    if cfg.serial.heartbeat_interval_s * 1000.0 >= cfg.serial.hold_ms:
        out.append(("serial.heartbeat_interval_s",
                    f"expected a period shorter than serial.hold_ms "
                    f"({cfg.serial.hold_ms} ms), or an idle host trips the firmware "
                    f"failsafe, got {cfg.serial.heartbeat_interval_s:g} s"))
    if cfg.serial.release_ms < cfg.serial.hold_ms:
        out.append(("serial.release_ms", f"expected a value >= serial.hold_ms "
                                         f"({cfg.serial.hold_ms} ms), got "
                                         f"{cfg.serial.release_ms} ms"))
    if cfg.serial.reconnect_backoff_max_s < cfg.serial.reconnect_backoff_min_s:
        out.append(("serial.reconnect_backoff_max_s", "expected a value >= reconnect_backoff_min_s"))
    return out


def _check_camera(cfg: Config) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    if cfg.camera.reopen_backoff_max_s < cfg.camera.reopen_backoff_min_s:
        out.append(("camera.reopen_backoff_max_s", "expected a value >= reopen_backoff_min_s"))
    if cfg.camera.exposure_us is not None and cfg.camera.auto_exposure != "manual":
        out.append(("camera.exposure_us", f"expected null unless camera.auto_exposure is "
                                          f"'manual' (the driver ignores a time under auto "
                                          f"exposure), got {cfg.camera.exposure_us:g} with "
                                          f"auto_exposure {cfg.camera.auto_exposure!r}"))
    if cfg.camera.auto_exposure == "manual" and cfg.camera.exposure_us is None:
        out.append(("camera.exposure_us", "expected an exposure time with camera.auto_exposure "
                                          "'manual', got null"))
    if cfg.camera.source == "replay" and not cfg.camera.replay_path:
        out.append(("camera.replay_path", "expected a video file or image folder for source "
                                          "'replay', got null"))
    r = cfg.ui.touch_range
    if r is not None and not (r[0] < r[1] and r[2] < r[3]):
        out.append(("ui.touch_range", f"expected x_min < x_max and y_min < y_max (mirroring is "
                                      f"ui.touch_transform's flip_x / flip_y), got {list(r)}"))
    return out


def _check_telemetry(cfg: Config) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    if cfg.telemetry.tcp_port and not cfg.telemetry.tcp_token:
        out.append(("telemetry.tcp_token", "expected a token when tcp_port is set, got null"))
    try:
        mode = int(cfg.telemetry.socket_mode, 8)
        if not 0 <= mode <= 0o777:
            raise ValueError
    except ValueError:
        out.append(("telemetry.socket_mode",
                    f"expected an octal mode such as '0660', got {cfg.telemetry.socket_mode!r}"))
    return out


def _check_sim(cfg: Config) -> list[tuple[str, str]]:
    prof = cfg.sim.profile
    if prof in MOTION_PROFILES:
        return []
    if not prof.lower().endswith(".csv"):
        return [("sim.profile", f"expected one of {', '.join(map(repr, MOTION_PROFILES))} "
                                f"or a .csv file, got {prof!r}")]
    if not Path(prof).exists():
        return [("sim.profile", f"file not found: {prof!r}")]
    return []


# Constraints between fields, one check per section, in the order their errors are listed.
_SECTION_CHECKS = (_check_kinematics, _check_servos, _check_control, _check_serial,
                   _check_camera, _check_telemetry, _check_sim)


def _cross_checks(cfg: Config) -> list[tuple[str, str]]:
    """Constraints between fields, as (key path, message) pairs."""
    return [err for check in _SECTION_CHECKS for err in check(cfg)]


def parse_config(data: Any, source: str = "<config>", base_dir: Path | None = None) -> Config:
    """Validate an already-parsed mapping into a :class:`Config`; raise ConfigError with all errors."""
    loader = _Loader(source, base_dir or Path.cwd())
    if isinstance(data, dict) and "sim" in data and isinstance(data["sim"], dict):
        prof = data["sim"].get("profile")
        if isinstance(prof, str) and prof.lower().endswith(".csv") and not os.path.isabs(prof):
            data = dict(data, sim=dict(data["sim"], profile=str(loader.base_dir / prof)))
    cfg = loader.dataclass_value(Config, data, "")
    if cfg is _INVALID:
        raise ConfigError(loader.errors)
    for path, msg in _cross_checks(cfg):
        loader.error(path, msg)
    if loader.errors:
        raise ConfigError(loader.errors)
    return cfg


def read_small_text(path: str | os.PathLike, max_bytes: int, what: str = "file") -> str:
    """The UTF-8 text of a regular file of at most ``max_bytes``; ValueError with one line
    otherwise (a directory, a device such as /dev/zero, a FIFO, a huge file: never read
    unbounded)."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise ValueError("file not found") from None
    except OSError as exc:
        raise ValueError(f"cannot read: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ValueError(f"expected a {what}, got a directory")
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"expected a regular {what}, got a device, FIFO or socket")
    if st.st_size > max_bytes:
        raise ValueError(f"{st.st_size} bytes; expected a {what} of at most {max_bytes} bytes")
    try:
        with open(p, "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise ValueError(f"cannot read: {exc.strerror or exc}") from None
    if len(data) > max_bytes:
        raise ValueError(f"expected a {what} of at most {max_bytes} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8 text (byte {exc.start})") from None


# A config file is a few kB; 1 MiB is far beyond any real one and keeps a mistaken path
# (a video, a disk image) from being read into memory.
CONFIG_MAX_BYTES = 1 << 20


def load_config(path: str | os.PathLike) -> Config:
    """Load and validate a YAML config file. Raises ConfigError (one line per error)."""
    source = str(path)
    try:
        text = read_small_text(path, CONFIG_MAX_BYTES, "YAML file")
    except ValueError as exc:
        raise ConfigError([f"{source}: {exc}"]) from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        what = "YAML error" if isinstance(exc, yaml.constructor.ConstructorError) \
            else "YAML syntax error"
        raise ConfigError([f"{source}: {where}{what}: {problem}"]) from None
    if data is None:
        raise ConfigError([f"{source}: empty file; expected a mapping with at least 'calibration'"])
    return parse_config(data, source, Path(path).resolve().parent)


def config_to_dict(obj: Any) -> Any:
    """Plain YAML-able data of a config (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: config_to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [config_to_dict(x) for x in obj]
    return obj


def replace_in(cfg: Any, dotted: str, value: Any) -> Any:
    """Return a copy of a frozen config with one dotted key replaced (no validation)."""
    head, _, rest = dotted.partition(".")
    if not rest:
        return dataclasses.replace(cfg, **{head: value})
    return dataclasses.replace(cfg, **{head: replace_in(getattr(cfg, head), rest, value)})


def render_reference() -> str:
    """Markdown reference of every option, generated from the schema (docs/config.md)."""
    lines = ["# Configuration reference", "",
             "Generated from `gimbal_vbac/config.py` by `gimbal-vbac config reference`; a test "
             "fails when this file and the schema differ.", "",
             "Relative paths are resolved against the directory of the config file. Keys left "
             "out take the default. Unknown keys are errors.", ""]

    def walk(cls: type, prefix: str) -> None:
        hints = typing.get_type_hints(cls)
        rows: list[str] = []
        nested = []
        for f in dataclasses.fields(cls):
            tp, optional = _unwrap_optional(hints[f.name])
            key = f"{prefix}.{f.name}" if prefix else f.name
            if dataclasses.is_dataclass(tp):
                nested.append((tp, key))
                continue
            if typing.get_origin(tp) is tuple and dataclasses.is_dataclass(typing.get_args(tp)[0]):
                nested.append((typing.get_args(tp)[0], f"{key}[i]"))
                continue
            m = f.metadata
            if f.default is not dataclasses.MISSING:
                default = f.default
            elif f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            else:
                default = "(required)"
            if typing.get_origin(tp) is tuple:
                tname = f"list of {m.get('length')} {typing.get_args(tp)[0].__name__}"
            else:
                tname = tp.__name__ + (" or null" if optional else "")
            allowed = _expectation("", m).strip() or "any"
            dflt = "null" if default is None else (list(default) if isinstance(default, tuple) else default)
            if isinstance(dflt, bool):
                dflt = str(dflt).lower()
            rows.append(f"| `{key}` | {tname} | `{dflt}` | {m.get('unit') or ''} | {allowed} | "
                        f"{m.get('doc', '')} |")
        if rows:
            lines.extend([f"## `{prefix}`", "", (cls.__doc__ or "").strip().splitlines()[0], "",
                          "| key | type | default | unit | allowed | description |",
                          "|---|---|---|---|---|---|", *rows, ""])
        for sub, key in nested:
            walk(sub, key)

    walk(Config, "")
    return "\n".join(lines)
