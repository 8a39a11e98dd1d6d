"""tools/bench_known_plant.py: the kinematic loop it runs is the controller holding a real plant
of the box (by value: the law's accuracy with and without the plant's own model)."""

import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))

import bench_known_plant as bench  # noqa: E402

from gimbal_vbac.config import SIM_CONFIG  # noqa: E402


def test_knowing_the_plant_per_servo_and_its_play_each_lower_the_error():
    """6 s of the handheld base on two box plants. Plant 2 (38 ms of camera latency, servos of
    10-13 Hz): the shipped model (one response for three servos, 22 ms) is stepped down to
    `none`, ~2.1 deg; the true per-servo model ~0.8. Plant 5 (11 ms, servos of 6.3, 8.7 and
    15 Hz): the true model ~0.69 deg, with the play compensated as well ~0.46 (measured
    here; the margins below are 25 % and more)."""
    rms = {(p, m): bench._run((str(SIM_CONFIG), p, m, 6.0, 1))[2]
           for p in (2, 5) for m in bench.MODELS}
    assert all(math.isfinite(v) for v in rms.values())
    assert rms[(2, "known")] < 0.5 * rms[(2, "shipped")]
    assert rms[(5, "known")] < rms[(5, "shipped")]
    assert rms[(5, "known+play")] < 0.8 * rms[(5, "known")]
    assert rms[(5, "known+play")] < 0.6


def test_the_true_model_is_the_plants_per_servo():
    from gimbal_vbac.config import load_config, replace_in
    from gimbal_vbac.sim.plant import random_plant
    cfg = replace_in(load_config(SIM_CONFIG), "sim.plant", "random")
    plant = random_plant(cfg, 5)
    model = bench.true_model(plant, play=True)
    for s, j in zip(plant.servos, model.joints):
        assert (j.natural_hz, j.damping) == (s.natural_hz, s.damping)
        assert model.latency_s + j.delay_s == pytest.approx(plant.camera.latency_s + s.dead_time_s)
        assert j.backlash_rad == pytest.approx(math.radians(s.backlash_deg))
    assert all(j.backlash_rad == 0 for j in bench.true_model(plant, play=False).joints)
