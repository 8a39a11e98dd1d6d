"""The plant file (gimbal_vbac/ident/plant_file.py): written atomically and read back, one-line
errors naming the file and the key, ``control.plant_file`` validated with the config and
used by the law; the online estimate against it (ident/drift.py) and in telemetry."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import yaml

from gimbal_vbac.config import SIM_CONFIG, ConfigError, load_config, replace_in
from gimbal_vbac.ident.drift import DriftWatch
from gimbal_vbac.ident.plant_file import (PlantFile, PlantFileError, ServoFit, ServosFit,
                                          apply_plant_file, load_plant_file,
                                          plant_timing_model, render_plant_file,
                                          write_plant_file)
from gimbal_vbac.telemetry import Telemetry

REPO = Path(__file__).resolve().parents[2]


def servo(**kw) -> ServoFit:
    base = dict(delay_s=0.0301, delay_se_s=0.0002, response="second_order", lag_s=0.024,
                lag_se_s=0.0003, first_order_residual_deg=0.03, second_order_residual_deg=0.005,
                gain=0.98, rate_min_deg_s=150.0, backlash_deg=0.4, natural_hz=9.5,
                natural_se_hz=0.1, damping=0.72, rate_deg_s=None, deadband_us=1.75,
                chirp_residual_deg=0.01)
    base.update(kw)
    return ServoFit(**base)


def plant(**kw) -> PlantFile:
    base = dict(version=1, servo_period_s=0.02, transport_delay_s=0.0004,
                actuation_delay_s=0.0114, camera_latency_s=0.0301,
                camera_latency_uncertainty_s=0.0006, response="second_order",
                servo_lag_s=0.024, servo_lag_uncertainty_s=0.002, servo_natural_hz=9.5,
                servo_damping=0.72, identified_on="test",
                servos=ServosFit(yaw=servo(), pitch=None, roll=servo(delay_s=0.0305)))
    base.update(kw)
    return PlantFile(**base)


def test_round_trip_with_units(tmp_path):
    p = tmp_path / "plant.yaml"
    pf = plant()
    write_plant_file(p, pf)
    assert load_plant_file(p) == pf
    text = p.read_text()
    assert "camera_latency_s: 0.0301  # s" in text and "pitch: null" in text
    assert "servo_natural_hz: 9.5  # Hz" in text
    assert not list(tmp_path.glob(".plant.yaml.*"))          # no temporary left


@pytest.mark.parametrize("edit, fragment", [
    (lambda d: d.update(camera_latency_s="fast"),
     "plant.yaml: camera_latency_s: expected a number in [0, 1], got 'fast'"),
    (lambda d: d["servos"]["yaw"].update(natural_hz=-3),
     "plant.yaml: servos.yaw.natural_hz: expected a number in (0, 200], got -3"),
    (lambda d: d.update(latency=1), "plant.yaml: latency: unknown key"),
    (lambda d: d.pop("servo_lag_s"), "plant.yaml: servo_lag_s: missing required key"),
    (lambda d: d.update(response="third_order"),
     "plant.yaml: response: expected one of 'first_order', 'second_order'"),
    (lambda d: d.update(version=7), "plant.yaml: version: expected one of 1, got 7"),
    (lambda d: d.update(servo_natural_hz=None),
     "plant.yaml: servo_natural_hz: expected servo_natural_hz and servo_damping"),
    (lambda d: d.update(servos={"yaw": None}), "plant.yaml: servos: expected at least one"),
])
def test_bad_files_one_line_naming_file_and_key(tmp_path, edit, fragment):
    p = tmp_path / "plant.yaml"
    data = yaml.safe_load(render_plant_file(plant()))
    edit(data)
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(PlantFileError) as exc:
        load_plant_file(p)
    assert any(fragment in line for line in exc.value.errors), exc.value.errors
    assert all("\n" not in line for line in exc.value.errors)


@pytest.mark.parametrize("content, fragment", [
    ("", "empty file"), ("a: [", "YAML error"), (None, "expected a YAML file, got a directory")])
def test_unreadable_files(tmp_path, content, fragment):
    p = tmp_path / "plant.yaml"
    if content is None:
        p.mkdir()
    else:
        p.write_text(content)
    with pytest.raises(PlantFileError) as exc:
        load_plant_file(p)
    assert len(exc.value.errors) == 1 and fragment in exc.value.errors[0]


def test_config_names_both_files(tmp_path):
    bad = tmp_path / "plant.yaml"
    bad.write_text(render_plant_file(plant()).replace("servo_lag_s: 0.024", "servo_lag_s: -1"))
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text(f"calibration: {{file: {REPO / 'calib/sim_640x480.yaml'}}}\n"
                        f"control: {{plant_file: plant.yaml}}\n")
    with pytest.raises(ConfigError) as exc:
        load_config(cfg_file)
    assert exc.value.errors == [f"{cfg_file}: control.plant_file: {bad}: servo_lag_s: expected "
                                f"a number in [0, 1], got -1.0"]
    cfg_file.write_text(f"calibration: {{file: {REPO / 'calib/sim_640x480.yaml'}}}\n"
                        f"control: {{plant_file: missing.yaml}}\n")
    with pytest.raises(ConfigError, match="control.plant_file: file not found"):
        load_config(cfg_file)


def test_the_law_uses_the_plant_file(tmp_path):
    from gimbal_vbac.control.core import ControlCore
    p = tmp_path / "plant.yaml"
    write_plant_file(p, plant())
    cfg = replace_in(load_config(SIM_CONFIG), "control.plant_file", str(p))
    ff = apply_plant_file(cfg, load_plant_file(p)).control.feedforward
    assert (ff.camera_latency_s, ff.actuation_delay_s, ff.transport_delay_s, ff.servo_lag_s,
            ff.servo_natural_hz, ff.servo_damping) == (0.0301, 0.0114, 0.0004, 0.024, 9.5, 0.72)
    core = ControlCore(apply_plant_file(cfg, load_plant_file(p)))
    assert core.camera_latency_s == 0.0301 and core.servo.delay_s == 0.0114
    assert core.servo.natural_hz == 9.5 and core.servo.damping == 0.72
    est, converged = core.loop_estimate()
    assert (est.camera_latency_s, est.servo_lag_s) == (0.0301, 0.024) and not converged
    first = apply_plant_file(cfg, plant(response="first_order", servo_natural_hz=None))
    assert first.control.feedforward.servo_natural_hz is None


def test_drift_watch_needs_a_confirmed_move_and_reports_changes():
    w = DriftWatch(plant())
    tol = w.tolerance("camera_latency_s")
    assert tol == pytest.approx(0.0006 + 0.05 * 0.0301)
    assert w.update(0.040, 0.024, converged=True, updates=0) is None      # never moved
    assert w.update(0.040, 0.024, converged=False, updates=2) is None     # not confirmed
    line = w.update(0.040, 0.024, converged=True, updates=2)
    assert line.startswith("loop estimate off the plant file: camera latency 40.0 ms, the file "
                           "says 30.1 +- 2.1 ms")
    assert w.update(0.041, 0.024, converged=True, updates=3) is None      # still off: once
    assert w.update(0.0301 + 0.9 * tol, 0.024, True, 4) == \
        "loop estimate back within the plant file's values"
    assert "servo lag" in w.update(0.0301, 0.040, True, 5)


def test_telemetry_carries_the_estimate():
    t = Telemetry(est_camera_latency_ms=31.25, est_servo_lag_ms=22.5, est_servo_natural_hz=9.8,
                  est_converged=True, est_updates=3, plant_drift="loop estimate off")
    d = t.to_json()
    assert (d["est_camera_latency_ms"], d["est_servo_lag_ms"], d["est_servo_natural_hz"],
            d["est_converged"], d["est_updates"], d["plant_drift"]) == \
        (31.25, 22.5, 9.8, True, 3, "loop estimate off")
    back = Telemetry.from_json(d)
    assert back.est_camera_latency_ms == 31.25 and back.est_updates == 3
    assert back.plant_drift == "loop estimate off" and back.est_converged
    plain = Telemetry.from_json(Telemetry().to_json())
    assert math.isnan(plain.est_servo_natural_hz) and plain.plant_drift == ""


def test_the_law_runs_each_servos_own_fit():
    """The servos differ (the plant box draws each on its own): the law's model takes each
    identified servo's response and delay, a servo not identified the file's mean response."""
    from gimbal_vbac.control.core import ControlCore
    from gimbal_vbac.control.servo_estimate import JointResponse
    pf = plant(servos=ServosFit(
        yaw=servo(delay_s=0.0290, response="first_order", lag_s=0.031, natural_hz=None,
                  damping=None),
        pitch=None,
        roll=servo(delay_s=0.0320, natural_hz=12.0, damping=0.6)))
    model = plant_timing_model(pf)
    assert model.latency_s == 0.0301
    play = math.radians(0.4)           # servo()'s backlash_deg
    assert model.joints == (JointResponse(0.031, None, 0.75, pytest.approx(-0.0011), play),
                            JointResponse(0.024, 9.5, 0.72, 0.0, 0.0),
                            JointResponse(0.024, 12.0, 0.6, pytest.approx(0.0019), play))
    cfg = load_config(SIM_CONFIG)
    core = ControlCore(apply_plant_file(cfg, pf))
    core.set_timing_model(model)
    assert core.servo.joints == model.joints and core.camera_latency_s == 0.0301
    law = core.law_impl
    assert law.config_model == model and law.guard.arm.model == model
    assert law.level_name == "full"            # measured, not guessed: no climb from rate
    # the estimator starts from the same per-servo model
    assert law.estimator.delays_s == pytest.approx([0.0290, 0.0301, 0.0320])
    assert law.estimator.orders == [False, True, True]
