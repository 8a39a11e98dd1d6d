"""The identification's model and fits on synthetic records (gimbal_vbac/ident/fit.py,
excite.py): known parameters in, the same parameters out; and the model against the
simulator's servo physics, the structure it assumes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gimbal_vbac.config import SIM_CONFIG, load_config
from gimbal_vbac.ident import fit as F
from gimbal_vbac.ident.excite import CHIRP_SPEED_DEG_S, plan_joint
from gimbal_vbac.sim.plant import Plant, random_plant
from gimbal_vbac.sim.servos import ServoPhysics

CFG = load_config(SIM_CONFIG)
PERIOD = 0.02
FPS = 45.0
TICK_RAD = math.radians(0.05)            # 0.5 us at 10 us/deg


def record(plan, truth: F.ResponseFit, *, J=1, noise_deg=0.005, jitter_s=0.0, late=0.0,
           seed=0, t0=0.3) -> F.JointRecord:
    """A record as the identifier makes one: each setpoint written half a period before the
    period that takes it, frames at 45 fps stamped exposure + latency (+ jitter, + a frame
    period when late), angles from the model with ``truth`` plus white noise."""
    rng = np.random.default_rng(seed)
    n_first = round(t0 / PERIOD)
    t_write = np.array([(n_first + sp.period) * PERIOD - F.LEAD_S - PERIOD / 2
                        for sp in plan.setpoints])
    empty = F.JointRecord(0, "yaw", TICK_RAD, (0.0, PERIOD), t_write,
                          np.array([sp.ticks for sp in plan.setpoints]),
                          [sp.phase for sp in plan.setpoints],
                          np.array([sp.reversal for sp in plan.setpoints]),
                          np.zeros(0), np.zeros(0), np.zeros(0))
    t_end = (n_first + plan.periods) * PERIOD + 0.2
    k = np.arange(math.ceil(t0 * FPS), int(t_end * FPS))
    t_exp = k / FPS
    latency = truth.delay_s
    stamps = t_exp + latency + jitter_s * rng.standard_normal(len(k)) \
        + (rng.random(len(k)) < late) / FPS
    n0 = n_first - F.SETTLE_PERIODS
    n1 = int(t_end / PERIOD) + 2
    # the truth at the exposures (the model's delay is the latency: evaluate at t_exp + D)
    angle = F.model_at(empty, truth, t_exp + latency, n0, n1, -1, J)
    angle = angle + math.radians(noise_deg) * rng.standard_normal(len(k))
    return dataclasses.replace(empty, t_frame_s=stamps, angle_rad=angle,
                               off_axis_rad=np.zeros(len(k)), frame_index=k)


def second_order(delay_s=0.035, hz=9.0, zeta=0.7, play_deg=0.8, gain=0.95) -> F.ResponseFit:
    return F.ResponseFit(2, delay_s, 2 * zeta / (2 * math.pi * hz), hz, zeta,
                         math.radians(play_deg) / abs(gain), gain, 0.01, 0, 0, 0, 0, {})


PLAN = plan_joint(3.0, 10.0, PERIOD)


def test_the_plan_fits_the_budget_and_its_speed_limit():
    # 14 s a joint: three joints and the checks stay under the 60 s
    assert PLAN.duration_s(PERIOD) < 14.0
    phases = [sp.phase for sp in PLAN.setpoints]
    assert phases.count("stairs") == 16 and sum(sp.reversal for sp in PLAN.setpoints
                                                if sp.phase == "stairs") == 4
    chirp = np.array([sp.ticks for sp in PLAN.setpoints if sp.phase == "chirp"], float)
    speed_deg_s = np.abs(np.diff(chirp)) * 0.05 / PERIOD
    assert speed_deg_s.max() <= CHIRP_SPEED_DEG_S * 1.05
    ticks = np.array([sp.ticks for sp in PLAN.setpoints])
    assert ticks.max() == 60 and ticks.min() == -60          # +-3 deg at 10 us/deg


def test_recovers_a_second_order_servo_with_play_and_deadband():
    truth = second_order()
    f = F.fit_joint(record(PLAN, truth, J=5))
    c = f.chosen
    assert c.order == 2
    assert abs(c.delay_s - truth.delay_s) < 0.5e-3
    assert abs(c.natural_hz / truth.natural_hz - 1) < 0.03
    assert abs(c.damping - truth.damping) < 0.03
    assert abs(math.degrees(f.backlash_rad) - 0.8) < 0.05
    assert abs(c.gain / truth.gain - 1) < 1e-3
    assert f.deadband_ticks == 5 and f.deadband_us == 2.25
    assert f.rate_rad_s is None                      # 3 deg steps: no rate limit reached
    assert f.chirp_relative < 0.05 and f.outliers == 0


def test_recovers_a_first_order_servo_and_prefers_first_order():
    truth = F.ResponseFit(1, 0.025, 0.03, None, None, math.radians(0.3), 1.0, 0.0, 0, 0, 0,
                          0, {})
    f = F.fit_joint(record(PLAN, truth))
    assert f.chosen.order == 1
    assert abs(f.chosen.delay_s - 0.025) < 0.5e-3
    assert abs(f.chosen.lag_s / 0.03 - 1) < 0.05


def test_jitter_and_late_frames_do_not_bias_the_delay():
    """5 ms RMS of delivery jitter and 2 % of frames a period late (the plant box's worst)
    are taken out by the camera's frame clock (the stamps' robust line over the index)."""
    truth = second_order(delay_s=0.06)
    rec = record(PLAN, truth, jitter_s=0.005, late=0.02, seed=3)
    assert np.abs(rec.t_regular_s - (rec.frame_index / FPS + 0.06)).max() < 1e-3
    f = F.fit_joint(rec)
    assert abs(f.chosen.delay_s - 0.06) < 1e-3
    assert abs(f.chosen.natural_hz / truth.natural_hz - 1) < 0.05


def test_a_wrong_direction_is_a_negative_gain():
    f = F.fit_joint(record(PLAN, second_order(gain=-1.0)))
    assert f.chosen.gain == pytest.approx(-1.0, rel=2e-3)
    assert abs(math.degrees(f.backlash_rad) - 0.8) < 0.05


def test_the_model_is_the_simulators_servo():
    """The fit's model against ServoPhysics (sim/servos.py) on the plan's pulses, with a
    plant from the box: second order, rate limit, deadband, backlash, scale (dead time and
    centre offset are delays and offsets, fitted as such)."""
    sp = dataclasses.replace(random_plant(CFG, 3).servos[2], dead_time_s=0.0,
                             centre_offset_us=0.0)
    phys = ServoPhysics(CFG, 0.0, plant=Plant((sp, sp, sp), random_plant(CFG, 3).camera))
    rec = record(PLAN, second_order(), noise_deg=0.0)        # only for its setpoints
    n_eff = rec.period_of(rec.t_write_s)
    n0, n1 = int(n_eff[0]) - 10, int(n_eff[-1]) + 20
    ticks = F.held_ticks(rec, n0, n1)
    t_grid, q = [], []
    for i, tk in enumerate(ticks):
        t = (n0 + i) * PERIOD
        phys.advance_to(t)
        phys.command(np.array([1500.0 + 0.5 * tk, 1500.0, 1500.0]))
        for m in range(20):
            phys.advance_to(t + 0.001 * m)
            t_grid.append(t + 0.001 * m)
            q.append(phys.q_rad[0])
    g = 1.0 / sp.scale
    J = math.floor(2 * sp.deadband_us) + 1
    fit = F.ResponseFit(2, 0.0, 0.0, sp.natural_hz, sp.damping,
                        math.radians(sp.backlash_deg) / g, g, 0.0, 0, 0, 0, 0, {})
    t_grid, q = np.array(t_grid), np.array(q)
    model = F.model_at(rec, fit, t_grid, n0, n1, -1, J, math.radians(sp.rate_deg_s))
    # the start states differ (the physics starts at home, the model settled): compare the
    # motion from the staircase on, up to a constant
    sel = t_grid >= rec.t_period(n_eff[rec.phase_index("stairs")[0]])
    d = (q - model)[sel]
    assert math.degrees(np.abs(d - np.median(d)).max()) < 1e-3
