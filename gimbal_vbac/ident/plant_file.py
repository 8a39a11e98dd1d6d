"""The plant file: what ``gimbal-vbac identify`` measured, in the form the control law uses
(``control.plant_file``; docs/identify.md, "The plant file").

One schema (frozen dataclasses declared with the config's :func:`~gimbal_vbac.config.opt`),
one loader (the config's, so a bad file gets the same one-line errors naming the file and the
key: ``calib/plant.yaml: servos.yaw.natural_hz: expected a number in (0, 200], got -3``), one
writer (atomic, and the written text is loaded back before it replaces the old file).

The law uses the top level: ``camera_latency_s`` (exposure -> capture stamp, plus the
servos' dead time, which images cannot separate from it), ``actuation_delay_s`` (write ->
pulse, on average), ``transport_delay_s`` and one servo response for the three servos
(``response`` first_order with ``servo_lag_s``, or second_order with ``servo_natural_hz`` and
``servo_damping``; the host models one response: the mean over the joints identified). Each
servo's own fit is kept under ``servos``; the uncertainties are what the online estimate
(docs/control.md) is compared with.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import yaml

from .. import config as _config
from ..config import Config, opt, read_small_text, replace_in
from ..control.guard import TimingModel
from ..control.servo_estimate import JointResponse
from ..fileio import atomic_write

__all__ = ["ServoFit", "ServosFit", "PlantFile", "PlantFileError", "load_plant_file",
           "parse_plant_file", "write_plant_file", "apply_plant_file", "plant_timing_model",
           "render_plant_file",
           "JOINT_ROLES", "PLANT_FILE_VERSION"]

PLANT_FILE_VERSION = 1
JOINT_ROLES = ("yaw", "pitch", "roll")      # q1, q2, q3: the keys of ``servos``
PLANT_FILE_MAX_BYTES = 1 << 16


class PlantFileError(ValueError):
    """A plant file that cannot be used; ``errors`` holds one line each."""

    def __init__(self, errors: list[str]):
        self.errors = list(errors)
        super().__init__("\n".join(self.errors))


@dataclass(frozen=True)
class ServoFit:
    """One servo as ``identify`` measured it."""

    delay_s: float = opt(doc="Capture-stamp delay of this servo's motion: the camera latency "
                             "plus the servo's dead time.", unit="s", ge=0, le=1)
    delay_se_s: float = opt(doc="Standard error of delay_s.", unit="s", ge=0, le=1)
    response: str = opt(doc="The family that fits better (Bayesian information criterion).",
                        choices=("first_order", "second_order"))
    lag_s: float = opt(doc="First order: the time constant; second order: the equivalent lag "
                           "2 zeta / wn.", unit="s", ge=0, le=1)
    lag_se_s: float = opt(doc="Standard error of lag_s.", unit="s", ge=0, le=1)
    first_order_residual_deg: float = opt(doc="RMS residual of the first-order fit on the "
                                              "steps.", unit="deg", ge=0, le=90)
    second_order_residual_deg: float = opt(doc="RMS residual of the second-order fit on the "
                                               "steps.", unit="deg", ge=0, le=90)
    gain: float = opt(doc="Angle seen / angle commanded through the config's calibration: "
                          "negative for a wrong direction, 1/scale for a wrong us_per_deg.",
                      ge=-100, le=100)
    rate_min_deg_s: float = opt(doc="The fastest motion seen (a lower bound of the rate "
                                    "limit).", unit="deg/s", ge=0, le=10000)
    backlash_deg: float = opt(doc="Play between the horn and the camera stage.", unit="deg",
                              ge=0, le=45)
    natural_hz: Optional[float] = opt(None, "Natural frequency (second order).", unit="Hz",
                                      gt=0, le=200)
    natural_se_hz: Optional[float] = opt(None, "Standard error of natural_hz.", unit="Hz",
                                         ge=0, le=200)
    damping: Optional[float] = opt(None, "Damping ratio (second order).", gt=0, le=5)
    rate_deg_s: Optional[float] = opt(None, "Rate limit seen; null: not reached within the "
                                            "excitation.", unit="deg/s", gt=0, le=10000)
    deadband_us: Optional[float] = opt(None, "Deadband half-width (+-0.25 us); null: wider "
                                             "than the 12 us the excitation probes.", unit="us",
                                       ge=0, le=100)
    chirp_residual_deg: Optional[float] = opt(None, "RMS residual of the whole model on the "
                                                    "chirp.", unit="deg", ge=0, le=90)


@dataclass(frozen=True)
class ServosFit:
    """The joints identified (a joint not excited is null)."""

    yaw: Optional[ServoFit] = opt(None, "q1.")
    pitch: Optional[ServoFit] = opt(None, "q2.")
    roll: Optional[ServoFit] = opt(None, "q3.")


@dataclass(frozen=True)
class PlantFile:
    """The plant as identified: the law's model (top level) and each servo's fit."""

    version: int = opt(doc="Plant file format.", choices=(PLANT_FILE_VERSION,))
    servo_period_s: float = opt(doc="The firmware's servo period during the identification.",
                                unit="s", gt=0, le=1)
    transport_delay_s: float = opt(doc="Serial write -> firmware receipt (half the shortest "
                                       "PING round trip).", unit="s", ge=0, le=0.1)
    actuation_delay_s: float = opt(doc="Serial write -> the pulse using it, on average: "
                                       "transport + 1 ms + half a period.", unit="s", ge=0, le=1)
    camera_latency_s: float = opt(doc="Exposure -> capture stamp, plus the servos' dead time: "
                                      "the mean of the servos' delay_s.", unit="s", ge=0, le=1)
    camera_latency_uncertainty_s: float = opt(doc="How far the true value may be: twice the "
                                                  "standard error, or half the spread over the "
                                                  "servos when larger.", unit="s", ge=0, le=1)
    response: str = opt(doc="The law's servo model: the family most servos fit better.",
                        choices=("first_order", "second_order"))
    servo_lag_s: float = opt(doc="The law's servo lag (second order: 2 zeta / wn), mean over the "
                                 "servos.", unit="s", ge=0, le=1)
    servo_lag_uncertainty_s: float = opt(doc="As camera_latency_uncertainty_s, for servo_lag_s.",
                                         unit="s", ge=0, le=1)
    servo_natural_hz: Optional[float] = opt(None, "The law's natural frequency (second order), "
                                                  "mean over the servos.", unit="Hz", gt=0,
                                            le=200)
    servo_damping: Optional[float] = opt(None, "The law's damping ratio (second order).", gt=0,
                                         le=5)
    identified_on: str = opt("", "When and with which config it was identified (free text).")
    servos: ServosFit = opt(ServosFit, "Each servo's fit.")


def _check(pf: PlantFile) -> list[tuple[str, str]]:
    out = []
    if pf.response == "second_order" and (pf.servo_natural_hz is None or pf.servo_damping is None):
        out.append(("servo_natural_hz", "expected servo_natural_hz and servo_damping for "
                                        "response second_order, got null"))
    for role in JOINT_ROLES:
        s = getattr(pf.servos, role)
        if s is not None and s.response == "second_order" and \
                (s.natural_hz is None or s.damping is None):
            out.append((f"servos.{role}.natural_hz", "expected natural_hz and damping for "
                                                     "response second_order, got null"))
    if all(getattr(pf.servos, r) is None for r in JOINT_ROLES):
        out.append(("servos", "expected at least one servo's fit"))
    return out


def parse_plant_file(data, source: str = "<plant file>") -> PlantFile:
    """Validate a parsed mapping; PlantFileError with every error, one line each."""
    loader = _config._Loader(source, Path.cwd())
    pf = loader.dataclass_value(PlantFile, data, "")
    if pf is _config._INVALID:
        raise PlantFileError(loader.errors)
    for path, msg in _check(pf):
        loader.error(path, msg)
    if loader.errors:
        raise PlantFileError(loader.errors)
    return pf


def load_plant_file(path) -> PlantFile:
    """Load and validate a plant file; PlantFileError (lines naming the file and key)."""
    source = str(path)
    try:
        text = read_small_text(path, PLANT_FILE_MAX_BYTES, "YAML file")
    except ValueError as exc:
        raise PlantFileError([f"{source}: {exc}"]) from None
    try:
        data = yaml.load(text, Loader=_config._UniqueKeyLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise PlantFileError([f"{source}: {where}YAML error: {problem}"]) from None
    if data is None:
        raise PlantFileError([f"{source}: empty file; expected a plant file from "
                              f"`gimbal-vbac identify`"])
    return parse_plant_file(data, source)


# ---- writing -----------------------------------------------------------------------------

def _scalar(v) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(float(f"{v:.6g}"))
    if isinstance(v, int):
        return str(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'


def render_plant_file(pf: PlantFile) -> str:
    """The file's text: one key a line, each with its unit and meaning as a comment."""
    lines = ["# The plant as `gimbal-vbac identify` measured it (docs/identify.md).",
             "# control.plant_file makes `run` and `sim` use it; the servo section is "
             "informative.", ""]

    def emit(obj, indent: str) -> None:
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                lines.append(f"{indent}{f.name}:")
                emit(v, indent + "  ")
                continue
            if f.name in JOINT_ROLES and v is None:
                lines.append(f"{indent}{f.name}: null")
                continue
            m = f.metadata
            note = (f"  # {m['unit']}" if m.get("unit") else "")
            lines.append(f"{indent}{f.name}: {_scalar(v)}{note}")
    emit(pf, "")
    return "\n".join(lines) + "\n"


def write_plant_file(path, pf: PlantFile) -> None:
    """Write atomically; the text is loaded back (and must give the same values) first."""
    text = render_plant_file(pf)

    def verify(tmp: Path) -> None:
        back = load_plant_file(tmp)
        if not _close(back, pf):
            raise PlantFileError([f"{path}: the written file reads back differently"])
    atomic_write(path, text, verify=verify)


def _close(a, b) -> bool:
    if dataclasses.is_dataclass(a) and dataclasses.is_dataclass(b):
        return all(_close(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-5, abs_tol=1e-12)
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return math.isclose(float(a), float(b), rel_tol=1e-5, abs_tol=1e-12)
    return a == b


# ---- using it ----------------------------------------------------------------------------

def plant_timing_model(pf: PlantFile):
    """The law's timing model with one response and delay per servo, from the servos' own
    fits (a servo not identified gets the file's mean response and no delay of its own)."""
    second = pf.response == "second_order"
    mean = JointResponse(pf.servo_lag_s, pf.servo_natural_hz if second else None,
                         pf.servo_damping if second and pf.servo_damping else 0.75)
    joints = []
    for role in JOINT_ROLES:
        fit = getattr(pf.servos, role)
        if fit is None:
            joints.append(mean)
            continue
        so = fit.response == "second_order"
        joints.append(JointResponse(fit.lag_s, fit.natural_hz if so else None,
                                    fit.damping if so else 0.75,
                                    fit.delay_s - pf.camera_latency_s,
                                    math.radians(fit.backlash_deg)))   # compensated: ControlCore
    return TimingModel.per_joint(pf.camera_latency_s, joints)


def apply_plant_file(cfg: Config, pf: PlantFile) -> Config:
    """The config with the law's model of the loop (control.feedforward) from the plant file."""
    second = pf.response == "second_order"
    for key, value in (("camera_latency_s", pf.camera_latency_s),
                       ("actuation_delay_s", pf.actuation_delay_s),
                       ("transport_delay_s", pf.transport_delay_s),
                       ("servo_lag_s", pf.servo_lag_s),
                       ("servo_natural_hz", pf.servo_natural_hz if second else None),
                       ("servo_damping", pf.servo_damping if second else
                        cfg.control.feedforward.servo_damping)):
        cfg = replace_in(cfg, f"control.feedforward.{key}", value)
    return cfg
