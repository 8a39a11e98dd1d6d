"""ServoPhysics.q_at for past times (what the rendered camera shows at a frame's exposure) and
the dead times of servos that differ (sim/servos.py)."""

import dataclasses
import math

import numpy as np
import pytest

from gimbal_vbac.config import SIM_CONFIG, load_config
from gimbal_vbac.sim.plant import Plant, nominal_plant, random_plant
from gimbal_vbac.sim.servos import ServoPhysics

CFG = load_config(SIM_CONFIG)


@pytest.mark.parametrize("plant", [nominal_plant(CFG), random_plant(CFG, 3)],
                         ids=["closed-form", "grid"])
def test_past_angles_are_the_trajectory_not_a_chord(plant):
    """Stepped only at the servo periods (as the harness does between frames), the angles
    asked for past instants are those of a copy stepped every 0.5 ms: not the straight line
    between the period starts (that chord was up to 0.6 deg off on a 1.5 deg step)."""
    coarse, dense = ServoPhysics(CFG, 0.0, plant=plant), ServoPhysics(CFG, 0.0, plant=plant)
    errs = []
    for k in range(40):
        t = 0.02 * k
        pulse = np.array([1500.0 + (15.0 if (k // 8) % 2 else -15.0), 1500.0, 1512.0])
        for s in (coarse, dense):
            s.advance_to(t)
            s.command(pulse)
        truth = []
        for i in range(1, 41):
            dense.advance_to(t + 0.0005 * i)
            truth.append((t + 0.0005 * i, dense.q_rad))
        coarse.advance_to(t + 0.02)
        errs += [np.abs(coarse.q_at(tq) - q).max() for tq, q in truth[:-1]]
    assert math.degrees(max(errs)) < 1e-9


def test_a_shorter_dead_time_acts_first_whatever_the_servo_order():
    s0 = dataclasses.replace(random_plant(CFG, 3).servos[0], backlash_deg=0.0, deadband_us=0.0,
                             centre_offset_us=0.0, scale=1.0)
    slow, fast = (dataclasses.replace(s0, dead_time_s=d) for d in (0.005, 0.001))
    phys = ServoPhysics(CFG, 0.0, plant=Plant((slow, fast, fast), random_plant(CFG, 3).camera))
    q0 = phys.q_rad
    phys.command(phys.pulse_us + np.array([30.0, 30.0, 0.0]))
    phys.advance_to(0.0035)
    moved = np.abs(phys.q_rad - q0) > 1e-9
    # servo 1 (1 ms) has moved, servo 0 (5 ms) has not, though its entry was queued first
    assert moved.tolist() == [False, True, False]
    phys.advance_to(0.006)
    assert abs(phys.q_rad[0] - q0[0]) > 1e-9
