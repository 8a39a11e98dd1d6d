"""The simulated plant by value (gimbal_vbac/sim/plant.py): the nominal plant is the sim.* keys,
a random plant is a reproducible draw from the plant box, and `sim.plant` / `sim.plant_seed`
pick between them through the validated config.

Statistical checks use enough draws that the tolerance is >= 4 standard errors of the
statistic (so a correct implementation fails about once in 10^4 runs, and not at all with
the fixed seeds used here); each tolerance is derived next to its assertion.
"""

import json
import math

import numpy as np
import pytest
import yaml

from gimbal_vbac.config import SIM_CONFIG, ConfigError, load_config, parse_config
from gimbal_vbac.sim.plant import (BOX, CameraPlant, Plant, ServoPlant, equivalent_lag_s,
                                   make_plant, nominal_plant, random_plant)
from gimbal_vbac.sim.servos import ServoPhysics

BASE = yaml.safe_load(SIM_CONFIG.read_text())

# ServoPlant field -> its BOX key (scale is drawn as 1 + the scale error)
SERVO_KEYS = {"natural_hz": "servo_natural_hz", "damping": "servo_damping",
              "rate_deg_s": "servo_rate_deg_s", "deadband_us": "servo_deadband_us",
              "backlash_deg": "servo_backlash_deg", "scale": "servo_scale_error",
              "centre_offset_us": "servo_centre_offset_us", "dead_time_s": "servo_dead_time_s"}
CAMERA_KEYS = {"latency_s": "camera_latency_s", "jitter_s": "camera_jitter_s",
               "late_fraction": "frame_late_fraction", "drop_fraction": "frame_drop_fraction",
               "exposure_step": "exposure_step", "noise_sigma": "noise_sigma"}
N_SEEDS = 1500


def config(sim=None, **sections):
    """configs/sim.yaml with some sim.* keys (and other sections) replaced, through the loader."""
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in BASE.items()}
    data["sim"] = dict(BASE["sim"], **(sim or {}))
    for name, value in sections.items():
        data[name] = value
    return parse_config(data, "x.yaml", SIM_CONFIG.parent)


@pytest.fixture(scope="module")
def cfg():
    return config()


@pytest.fixture(scope="module")
def draws(cfg):
    return [random_plant(cfg, seed) for seed in range(N_SEEDS)]


def servo_values(draws, field):
    v = np.array([getattr(s, field) for p in draws for s in p.servos], float)
    return v - 1.0 if field == "scale" else v


# ------------------------------------------------------------------------------ the box


def test_box_is_ordered_and_covers_the_shipped_nominal():
    for key, (lo, nom, hi) in BOX.items():
        assert lo <= nom <= hi and lo < hi, key
    # the source table's anchors (plant_box section 5): 0.5-3 frames of latency at 45 fps,
    # the SG90 fit's 10.8 Hz, the metal-gear dead band <= 5 us full width (2.5 half)
    assert BOX["camera_latency_s"][0] == pytest.approx(0.5 / 45, rel=0.02)
    assert BOX["camera_latency_s"][2] == pytest.approx(3.0 / 45, rel=0.02)
    assert BOX["servo_natural_hz"][1] == 10.8
    assert BOX["servo_deadband_us"][2] == 2.5
    # the shipped nominal plant (configs/sim.yaml) is one the box can draw
    nom = nominal_plant(config())
    inside = lambda key, v: BOX[key][0] <= v <= BOX[key][2]  # noqa: E731
    for s in nom.servos:
        assert inside("servo_rate_deg_s", s.rate_deg_s)
        assert inside("servo_deadband_us", s.deadband_us)
        # its 20 ms first-order lag is within the box's second-order equivalent lags
        # 2 zeta / wn: 2 * 0.5 / (2 pi 15) = 10.6 ms .. 2 * 0.9 / (2 pi 6) = 47.7 ms
        lags = [2 * z / (2 * math.pi * f) for z in BOX["servo_damping"][::2]
                for f in BOX["servo_natural_hz"][::2]]
        assert min(lags) <= s.lag_s <= max(lags)
    assert inside("camera_latency_s", nom.camera.latency_s)
    assert inside("noise_sigma", nom.camera.noise_sigma)


# ------------------------------------------------------------------------------ random


def test_random_plant_is_deterministic_per_seed(cfg):
    a, b = random_plant(cfg, 12345), random_plant(cfg, 12345)
    assert a == b and a.name == "random:12345"
    assert a.to_dict() == b.to_dict()


def test_random_plants_differ_between_seeds_and_servos(cfg):
    a, b = random_plant(cfg, 1), random_plant(cfg, 2)
    # every drawn number differs (a continuous draw repeats with probability 0)
    for field in SERVO_KEYS:
        assert getattr(a.servos[0], field) != getattr(b.servos[0], field), field
    for field in CAMERA_KEYS:
        assert getattr(a.camera, field) != getattr(b.camera, field), field
    # the three servos are drawn each on their own
    for field in SERVO_KEYS:
        vals = {getattr(s, field) for s in a.servos}
        assert len(vals) == 3, field


def test_random_plant_ignores_the_sim_plant_keys():
    """sim.plant random: the sim.* plant keys are not used (config doc of sim.plant)."""
    a = random_plant(config(), 9)
    b = random_plant(config({"servo_lag_s": 0.05, "servo_natural_hz": 3.0, "latency_frames": 2.5,
                             "servo_backlash_deg": 2.0, "camera_jitter_ms": 4.0,
                             "noise_sigma": 9.0}), 9)
    assert a == b


def test_random_servo_draws_stay_in_the_box_and_fill_it(draws):
    n = 3 * N_SEEDS
    for field, key in SERVO_KEYS.items():
        lo, _, hi = BOX[key]
        v = servo_values(draws, field)
        assert v.min() >= lo and v.max() <= hi, (field, v.min(), v.max())
        width = hi - lo
        # uniform: the extremes of n draws lie within ~1/n of the ends (P(miss 1 %) = 0.99^n)
        assert v.min() < lo + 0.01 * width and v.max() > hi - 0.01 * width, field
        # mean of a uniform: midpoint, standard error width / sqrt(12 n)
        se = width / math.sqrt(12 * n)
        assert abs(v.mean() - 0.5 * (lo + hi)) < 4.5 * se, field
    # a random plant is always a second-order servo (lag_s unused)
    assert all(s.lag_s == 0.0 and s.natural_hz is not None for p in draws for s in p.servos)


def test_random_camera_draws_stay_in_the_box(draws):
    n = N_SEEDS
    for field, key in CAMERA_KEYS.items():
        lo, _, hi = BOX[key]
        v = np.array([getattr(p.camera, field) for p in draws])
        assert v.min() >= lo and v.max() <= hi, (field, v.min(), v.max())
        assert v.min() < lo + 0.01 * (hi - lo) and v.max() > hi - 0.01 * (hi - lo), field
        if field != "latency_s":   # uniform ones
            se = (hi - lo) / math.sqrt(12 * n)
            assert abs(v.mean() - 0.5 * (lo + hi)) < 4.5 * se, field


def test_camera_latency_is_log_uniform(draws):
    lo, _, hi = BOX["camera_latency_s"]
    lat = np.array([p.camera.latency_s for p in draws])
    n = len(lat)
    # log-uniform: the median is the geometric mean (27.1 ms), not the midpoint (39 ms).
    # The sample median of a uniform in log space has standard error width / (2 sqrt(n)).
    width = math.log(hi / lo)
    se = width / (2 * math.sqrt(n))
    assert math.log(np.median(lat) / math.sqrt(lo * hi)) == pytest.approx(0.0, abs=4.5 * se)
    # 0.5-1 frame is as likely as 1-2 frames (docstring of random_plant): ln 2 / ln(hi/lo)
    frame = 1.0 / 45.0
    p = math.log(2.0) / width
    se_p = math.sqrt(p * (1 - p) / n)
    f1 = np.mean((lat >= 0.5 * frame) & (lat < frame))
    f2 = np.mean((lat >= frame) & (lat < 2 * frame))
    assert f1 == pytest.approx(p, abs=4.5 * se_p) and f2 == pytest.approx(p, abs=4.5 * se_p)
    # the log is uniform: its mean is the middle, its variance width^2 / 12
    logs = np.log(lat / lo)
    assert logs.mean() == pytest.approx(width / 2, abs=4.5 * width / math.sqrt(12 * n))
    assert logs.var() == pytest.approx(width ** 2 / 12, rel=0.1)


def test_equivalent_lag():
    s = random_plant(config(), 3).servos[0]
    assert equivalent_lag_s(s) == pytest.approx(2 * s.damping / (2 * math.pi * s.natural_hz))
    # the box's nominal second-order servo: 2 * 0.75 / (2 pi 10.8) = 22.1 ms (plant box 1.2)
    nom = ServoPlant(10.8, 0.75, 0.0, 550, 1.5, 0.25, 1.0, 0.0, 0.002)
    assert equivalent_lag_s(nom) == pytest.approx(0.0221, abs=5e-5)
    first = ServoPlant(None, 0.75, 0.031, 550, 1.5, 0.25, 1.0, 0.0, 0.002)
    assert equivalent_lag_s(first) == 0.031


# ------------------------------------------------------------------------------ nominal


def test_nominal_plant_is_the_sim_keys(cfg):
    p = nominal_plant(cfg)
    assert p.name == "nominal"
    for s, sc in zip(p.servos, cfg.servos):
        assert s == ServoPlant(natural_hz=None, damping=0.75, lag_s=0.02,
                               rate_deg_s=sc.max_speed_deg_s, deadband_us=0.5, backlash_deg=0.0,
                               scale=1.0, centre_offset_us=0.0, dead_time_s=0.0)
    assert p.camera == CameraPlant(latency_s=1.0 / 45.0, jitter_s=0.0, late_fraction=0.0,
                                   drop_fraction=0.0, exposure_step=0.0, noise_sigma=2.0)
    # the default, and what make_plant builds for it
    assert cfg.sim.plant == "nominal" and make_plant(cfg) == p


@pytest.mark.parametrize("key, value, where, expected", [
    ("servo_lag_s", 0.035, "servo.lag_s", 0.035),
    ("servo_natural_hz", 8.5, "servo.natural_hz", 8.5),
    ("servo_damping", 0.55, "servo.damping", 0.55),
    ("servo_rate_deg_s", 420.0, "servo.rate_deg_s", 420.0),
    ("servo_deadband_us", 2.0, "servo.deadband_us", 2.0),
    ("servo_backlash_deg", 0.4, "servo.backlash_deg", 0.4),
    ("servo_scale_error", -0.07, "servo.scale", 0.93),
    ("servo_dead_time_ms", 3.0, "servo.dead_time_s", 0.003),
    ("latency_frames", 1.5, "camera.latency_s", 1.5 / 45.0),
    ("camera_jitter_ms", 2.5, "camera.jitter_s", 0.0025),
    ("frame_late_fraction", 0.01, "camera.late_fraction", 0.01),
    ("frame_drop_fraction", 0.02, "camera.drop_fraction", 0.02),
    ("exposure_step", 0.05, "camera.exposure_step", 0.05),
    ("noise_sigma", 3.5, "camera.noise_sigma", 3.5),
])
def test_each_sim_key_overrides_the_nominal_plant(cfg, key, value, where, expected):
    p = make_plant(config({key: value}))
    ref = nominal_plant(cfg)
    part, field = where.split(".")
    if part == "servo":
        assert [getattr(s, field) for s in p.servos] == pytest.approx([expected] * 3)
        # nothing else changed
        for s, r in zip(p.servos, ref.servos):
            assert {k: v for k, v in vars(s).items() if k != field} == \
                {k: v for k, v in vars(r).items() if k != field}
        assert p.camera == ref.camera
    else:
        assert getattr(p.camera, field) == pytest.approx(expected)
        assert {k: v for k, v in vars(p.camera).items() if k != field} == \
            {k: v for k, v in vars(ref.camera).items() if k != field}
        assert p.servos == ref.servos


def test_nominal_rate_defaults_to_each_servos_max_speed_and_latency_to_the_fps():
    servos = [{"name": "yaw", "max_speed_deg_s": 300.0},
              {"name": "pitch", "zero_offset_deg": 90.0, "max_speed_deg_s": 450.0},
              {"name": "roll"}]
    p = make_plant(config({"latency_frames": 2.0}, servos=servos,
                          camera=dict(BASE["camera"], fps=30)))
    assert [s.rate_deg_s for s in p.servos] == [300.0, 450.0, 600.0]
    assert p.camera.latency_s == pytest.approx(2.0 / 30.0)


def test_sim_plant_random_builds_the_seeded_draw():
    c = config({"plant": "random", "plant_seed": 4242})
    p = make_plant(c)
    assert p == random_plant(c, 4242) and p.name == "random:4242"
    assert p != make_plant(config({"plant": "random", "plant_seed": 4243}))
    assert p != make_plant(config({"plant": "random"}))           # plant_seed default 0
    assert make_plant(config({"plant": "random"})) == random_plant(c, 0)
    # the report's `plant` is JSON and carries every drawn number
    d = json.loads(json.dumps(p.to_dict()))
    assert d["name"] == "random:4242"
    assert d["camera"]["latency_s"] == p.camera.latency_s
    assert [s["natural_hz"] for s in d["servos"]] == [s.natural_hz for s in p.servos]


def test_the_servo_physics_runs_the_plant_it_is_given():
    """What the harness does (ServoPhysics(cfg, ..., plant=world.plant)): the true pulse map
    carries the drawn scale and centre offset, and the physics takes the general path."""
    c = config({"plant": "random", "plant_seed": 77})
    p = make_plant(c)
    phys = ServoPhysics(c, 0.0, plant=p)
    np.testing.assert_allclose(phys.true_cal["us_per_deg"], [10.0 * s.scale for s in p.servos])
    np.testing.assert_allclose(phys.true_cal["center_pulse_us"],
                               [1500.0 + s.centre_offset_us for s in p.servos])
    np.testing.assert_allclose(phys.deadband_us, [s.deadband_us for s in p.servos])
    np.testing.assert_allclose(np.degrees(phys.v_max), [s.rate_deg_s for s in p.servos])
    assert not phys.closed_form
    assert ServoPhysics(c, 0.0).closed_form          # without plant=: the nominal plant


def test_sim_world_uses_make_plant():
    from gimbal_vbac.sim.world import SimWorld
    c = config({"plant": "random", "plant_seed": 31, "noise_sigma": 0.0})
    w = SimWorld(c, profile="still")
    assert w.plant == random_plant(c, 31)
    assert w.latency_s == w.plant.camera.latency_s
    cam = w.make_virtual_camera()
    assert cam.timing.plant == w.plant.camera


# ------------------------------------------------------------------------------ bad values


@pytest.mark.parametrize("key, value, expected", [
    ("plant", "randum", "sim.plant: expected one of 'nominal', 'random', got 'randum'; "
                        "did you mean 'random'?"),
    ("plant", 3, "sim.plant: expected one of 'nominal', 'random', got 3"),
    ("plant_seed", -1, "sim.plant_seed: expected an integer in [0, 4294967295], got -1"),
    ("plant_seed", 2 ** 32, "sim.plant_seed: expected an integer in [0, 4294967295], "
                            "got 4294967296"),
    ("plant_seed", 1.5, "sim.plant_seed: expected an integer in [0, 4294967295], got 1.5"),
    ("plant_seed", "seven", "sim.plant_seed: expected an integer in [0, 4294967295], "
                            "got 'seven'"),
    ("servo_natural_hz", 0, "sim.servo_natural_hz: expected a number in (0, 200], got 0.0"),
    ("servo_natural_hz", "fast", "sim.servo_natural_hz: expected a number in (0, 200], "
                                 "got 'fast'"),
    ("servo_damping", 6, "sim.servo_damping: expected a number in (0, 5], got 6.0"),
    ("servo_rate_deg_s", -5, "sim.servo_rate_deg_s: expected a number in (0, 5000], got -5.0"),
    ("servo_backlash_deg", 11, "sim.servo_backlash_deg: expected a number in [0, 10], got 11.0"),
    ("servo_scale_error", 0.6, "sim.servo_scale_error: expected a number in [-0.5, 0.5], "
                               "got 0.6"),
    ("servo_dead_time_ms", -1, "sim.servo_dead_time_ms: expected a number in [0, 100], "
                               "got -1.0"),
    ("camera_jitter_ms", 25, "sim.camera_jitter_ms: expected a number in [0, 20], got 25.0"),
    ("frame_late_fraction", -0.1, "sim.frame_late_fraction: expected a number in [0, 0.5], "
                                  "got -0.1"),
    ("frame_drop_fraction", 0.6, "sim.frame_drop_fraction: expected a number in [0, 0.5], "
                                 "got 0.6"),
    ("exposure_step", "big", "sim.exposure_step: expected a number in [0, 0.5], got 'big'"),
])
def test_bad_plant_keys_give_one_line_naming_the_key(key, value, expected):
    with pytest.raises(ConfigError) as exc:
        config({key: value})
    assert exc.value.errors == [f"x.yaml: {expected}"]


def test_bad_plant_keys_in_a_file_name_the_file(tmp_path):
    data = dict(BASE, calibration={"file": str(SIM_CONFIG.parent.parent / "calib"
                                               / "sim_640x480.yaml")},
                sim=dict(BASE["sim"], plant="random", plant_seed=-3, servo_damping="low"))
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    # every mistake at once, one line each, file and key first
    assert exc.value.errors == [
        f"{path}: sim.plant_seed: expected an integer in [0, 4294967295], got -3",
        f"{path}: sim.servo_damping: expected a number in (0, 5], got 'low'"]


def test_plant_is_frozen():
    p = make_plant(config())
    assert isinstance(p, Plant)
    with pytest.raises(AttributeError):
        p.camera.latency_s = 1.0  # type: ignore[misc]
