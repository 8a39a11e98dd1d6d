"""``gimbal-vbac identify`` on the simulated gimbal (issue 15, item 4): plants drawn from the
plant box with seeds chosen here, the fit against the simulated truth; calibration errors with
the right joint named; refusals; the plant file in the closed loop and the online estimate's
drift from it."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import re
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import yaml

from gimbal_vbac.config import SIM_CONFIG, load_config, replace_in
from gimbal_vbac.ident.cli import identify
from gimbal_vbac.ident.plant_file import load_plant_file, write_plant_file
from gimbal_vbac.ident.procedure import IdentifyError
from gimbal_vbac.sim.closed_loop import make_world, sim_config, simulate
from gimbal_vbac.sim.plant import equivalent_lag_s
from gimbal_vbac.sim.scene import low_texture_scene

REPO = Path(__file__).resolve().parents[2]
CFG = load_config(SIM_CONFIG)
SEEDS = (3, 5)              # two plants of the box: second-order servos 6-15 Hz, latency 11-40 ms


def plant_cfg(seed=None, **sim):
    cfg = replace_in(CFG, "sim.profile", "still")
    if seed is not None:
        cfg = replace_in(replace_in(cfg, "sim.plant", "random"), "sim.plant_seed", seed)
    for k, v in sim.items():
        cfg = replace_in(cfg, f"sim.{k}", v)
    return cfg


@pytest.fixture(scope="module", params=SEEDS)
def identified(request):
    return asyncio.run(identify(plant_cfg(request.param)))


def test_fits_the_simulated_truth_within_the_issues_bounds(identified, capsys):
    res = identified
    plant = res.extra["plant"]
    rows = []
    for f in res.fits:
        truth = plant.servos[f.joint]
        c = f.chosen
        delay_true = plant.camera.latency_s + truth.dead_time_s
        rows.append(f"  {plant.name} {f.name}: delay {c.delay_s * 1e3:.2f} ms (truth "
                    f"{delay_true * 1e3:.2f}), natural {c.natural_hz:.2f} Hz (truth "
                    f"{truth.natural_hz:.2f}), damping {c.damping:.2f} ({truth.damping:.2f}), "
                    f"lag {c.lag_s * 1e3:.1f} ms ({equivalent_lag_s(truth) * 1e3:.1f}), backlash "
                    f"{math.degrees(f.backlash_rad):.2f} deg ({truth.backlash_deg:.2f}), deadband "
                    f"{f.deadband_us} us ({truth.deadband_us:.2f}), gain {c.gain:.4f} "
                    f"({1 / truth.scale:.4f})")
        assert abs(c.delay_s - delay_true) <= 0.003
        assert c.order == 2                              # the box's servos are second-order
        assert abs(c.natural_hz / truth.natural_hz - 1) <= 0.20
        assert abs(c.gain * truth.scale - 1) < 0.01
        assert f.deadband_us is not None and abs(f.deadband_us - truth.deadband_us) <= 0.5
        assert abs(math.degrees(f.backlash_rad) - truth.backlash_deg) < 0.15
    with capsys.disabled():
        print(f"\n  identify {plant.name}: {res.duration_s:.1f} s of simulated time\n"
              + "\n".join(rows))
    assert res.duration_s <= 60.0                         # three joints
    assert res.problems == []
    assert res.plant.response == "second_order"
    mean_delay = sum(f.chosen.delay_s for f in res.fits) / 3
    assert res.plant.camera_latency_s == pytest.approx(mean_delay)
    assert res.plant.actuation_delay_s == pytest.approx(0.011, abs=0.0005)  # 1 ms + 20 ms / 2


def test_a_flipped_direction_and_a_scale_error_name_their_joint():
    """The config says yaw turns the other way than it does, and roll's servo needs 20 % more
    pulse per degree than the config thinks: both caught, each on its joint, pitch clean."""
    true_cfg = plant_cfg()
    world = make_world(true_cfg)
    s = world.plant.servos
    world.plant = dataclasses.replace(world.plant, servos=(s[0], s[1],
                                                           dataclasses.replace(s[2], scale=1.2)))
    wrong = replace_in(true_cfg, "servos", (dataclasses.replace(CFG.servos[0], direction=-1),
                                            CFG.servos[1], CFG.servos[2]))
    res = asyncio.run(identify(wrong, world=world))
    keys = [(p.name, p.key) for p in res.problems]
    assert keys == [("yaw", "servos[0].direction"), ("roll", "servos[2].us_per_deg")]
    assert "set servos[0].direction to +1 (now -1)" in res.problems[0].message
    assert "set servos[2].us_per_deg to 12 (now 10; +20 %)" in res.problems[1].message
    gains = [f.chosen.gain for f in res.fits]
    assert gains[0] == pytest.approx(-1.0, abs=0.01) and gains[2] == pytest.approx(1 / 1.2,
                                                                                   abs=0.01)


def _cli(*args, cwd=REPO):
    return subprocess.run([sys.executable, "-m", "gimbal_vbac", "identify", *args],
                          capture_output=True, text=True, cwd=cwd, timeout=600)


def _config_file(tmp_path, **sim) -> Path:
    data = yaml.safe_load(SIM_CONFIG.read_text())
    data["calibration"]["file"] = str(REPO / "calib" / "sim_640x480.yaml")
    data["sim"].update(sim)
    p = tmp_path / "sim.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def test_cli_scale_error_exits_1_names_the_key_writes_no_plant_file_but_the_plot(tmp_path):
    pytest.importorskip("matplotlib")       # in the test extra: never skipped in CI
    cfg = _config_file(tmp_path, servo_scale_error=0.2)
    out, plot = tmp_path / "plant.yaml", tmp_path / "fit.png"
    r = _cli("--config", str(cfg), "--joints", "roll", "--output", str(out), "--plot",
             str(plot), "--quiet")
    assert r.returncode == 1, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "calibration error" in ln]
    assert len(errors) == 1 and "roll turns 0.833 times the angle commanded: set " \
        "servos[2].us_per_deg to 12 (now 10; +20 %)" in errors[0]
    assert "not written" in r.stderr and not out.exists()
    assert r.stdout.startswith("roll: delay ") and "identification took" in r.stdout
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and plot.stat().st_size > 20_000


def test_cli_refuses_a_textureless_scene(tmp_path):
    scene = tmp_path / "flat.png"
    cv2.imwrite(str(scene), low_texture_scene())
    r = _cli("--config", str(_config_file(tmp_path, scene=str(scene))), "--output",
             str(tmp_path / "p.yaml"), "--quiet")
    assert r.returncode == 1
    assert re.fullmatch(r"gimbal-vbac identify: refused: too little texture: [0-9] corners "
                        r"tracked, need 20 \(point the camera at a static, textured scene\)",
                        r.stderr.strip()), r.stderr


def test_cli_refuses_a_moving_base(tmp_path):
    r = _cli("--config", str(SIM_CONFIG), "--motion", "handheld", "--output",
             str(tmp_path / "p.yaml"), "--quiet")
    assert r.returncode == 1
    line = r.stderr.strip()
    assert "\n" not in line and line.startswith("gimbal-vbac identify: refused: the view moved "
                                                "on its own: ")
    assert "while the servos held still (the base is not still" in line
    assert not (tmp_path / "p.yaml").exists()


def test_a_base_that_starts_moving_during_the_excitation_is_refused(tmp_path):
    csv = tmp_path / "late.csv"
    csv.write_text("t_s,yaw_deg,pitch_deg,roll_deg\n0,0,0,0\n4,0,0,0\n6,0,10,0\n")
    with pytest.raises(IdentifyError, match=r"the view moved on its own during the yaw "
                                            r"excitation: .* deg that no joint made"):
        asyncio.run(identify(plant_cfg(profile=str(csv))))


@pytest.mark.parametrize("args, fragment", [
    (["--joints", "yaw,tilt"], "--joints: expected a comma-separated list of yaw, pitch, roll, "
                               "got 'tilt'"),
    (["--joints", "yaw,yaw"], "--joints: 'yaw' given twice"),
    (["--amplitude-deg", "20"], "--amplitude-deg: expected 0.5 to 10 deg, got 20"),
    (["--amplitude-deg", "x"], "--amplitude-deg: expected a number > 0, got 'x'"),
    (["--plot", "fit.jpg"], "--plot: expected a .png file name, got 'fit.jpg'"),
    (["--motion", "orbit"], "--motion: invalid choice: 'orbit'"),
])
def test_cli_bad_flags_one_line_exit_2(tmp_path, args, fragment):
    r = _cli("--config", str(SIM_CONFIG), "--output", str(tmp_path / "p.yaml"), *args)
    assert r.returncode == 2, r.stderr
    assert fragment in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_cli_bad_output_and_board_only_flags(tmp_path):
    r = _cli("--config", str(SIM_CONFIG), "--output", str(tmp_path / "no" / "p.yaml"))
    assert r.returncode == 2 and "--output: directory does not exist" in r.stderr
    r = _cli("--output", str(tmp_path / "p.yaml"), "--plant-seed", "3")   # the board's config
    assert r.returncode == 2
    assert "--plant-seed/--motion: only with camera.source: sim" in r.stderr


def test_a_stale_plant_file_is_reported_in_the_log_the_message_and_the_report(tmp_path):
    """The plant file says the camera latency is 40 ms; the simulated camera's is 22 ms: the
    online estimate finds it, and the controller says so (the file is not changed)."""
    from gimbal_vbac.ident.plant_file import PlantFile, ServoFit, ServosFit
    servo = ServoFit(delay_s=0.04, delay_se_s=0.0002, response="first_order", lag_s=0.02,
                     lag_se_s=0.0002, first_order_residual_deg=0.003,
                     second_order_residual_deg=0.003, gain=1.0, rate_min_deg_s=150.0,
                     backlash_deg=0.0, deadband_us=0.75)
    stale = PlantFile(version=1, servo_period_s=0.02, transport_delay_s=0.0, actuation_delay_s=0.011,
                      camera_latency_s=0.040, camera_latency_uncertainty_s=0.001,
                      response="first_order", servo_lag_s=0.02, servo_lag_uncertainty_s=0.001,
                      servos=ServosFit(yaw=servo, pitch=servo, roll=servo))
    p = tmp_path / "plant.yaml"
    write_plant_file(p, stale)
    before = p.read_bytes()
    cfg = replace_in(sim_config(CFG, duration_s=8.0, motion="handheld", seed=1),
                     "control.plant_file", str(p))
    res = asyncio.run(simulate(cfg))
    est = res.report["loop_estimate"]
    assert est["plant_file"] == str(p) and est["converged"] and est["updates"] >= 1
    assert abs(est["camera_latency_s"] - 0.0222) < 0.004
    assert est["plant_drift"].startswith("loop estimate off the plant file: camera latency")
    assert "the file says 40.0 +- 3.0 ms" in est["plant_drift"]
    snap = res.controller.snapshot()
    assert snap.plant_drift == est["plant_drift"]
    assert abs(snap.est_camera_latency_ms - est["camera_latency_s"] * 1e3) < 1e-9
    assert p.read_bytes() == before
    assert load_plant_file(p) == stale
