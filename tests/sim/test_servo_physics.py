"""The servo physics' general path by value (gimbal_vbac/sim/servos.py): second-order response,
dead time, backlash, deadband, rate limit, true scale and centre, against closed forms; and
`second_order_transition` (gimbal_vbac/control/servo_estimate.py, shared by the physics and
the host's servo estimate) against an independent matrix exponential and the analytic
responses.

Angles in the physics are rad; the tests speak degrees (10 us/deg servos, home (0, 90, 0)).
"""

import dataclasses
import math

import numpy as np
import pytest

from gimbal_vbac.config import SIM_CONFIG, load_config, replace_in
from gimbal_vbac.control.servo_estimate import ServoEstimate, second_order_transition
from gimbal_vbac.sim.plant import CameraPlant, Plant, ServoPlant, equivalent_lag_s
from gimbal_vbac.sim.servos import ServoPhysics, lag_rate_limited

H = ServoPhysics.GRID_S          # the general path's integration grid, 0.5 ms
HOME_DEG = np.array([0.0, 90.0, 0.0])
CAMERA = CameraPlant(1 / 45, 0.0, 0.0, 0.0, 0.0, 2.0)
# no pulse quantisation: the ramps below move by less than the 0.5 us quantum per grid step
CFG = replace_in(load_config(SIM_CONFIG), "sim.servo_quantum_us", 0.0)
CFG_Q = load_config(SIM_CONFIG)          # the shipped 0.5 us quantum


def servo(**kw) -> ServoPlant:
    """An ideal servo (first-order 20 ms, fast, no play, no band), with ``kw`` changed."""
    base = ServoPlant(natural_hz=None, damping=0.75, lag_s=0.02, rate_deg_s=5000.0,
                      deadband_us=0.0, backlash_deg=0.0, scale=1.0, centre_offset_us=0.0,
                      dead_time_s=0.0)
    return dataclasses.replace(base, **kw)


def physics(*servos: ServoPlant, cfg=CFG) -> ServoPhysics:
    s = list(servos) + [servos[-1]] * (3 - len(servos))
    return ServoPhysics(cfg, 0.0, plant=Plant(tuple(s), CAMERA, "test"))


def record(phys: ServoPhysics, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(t, q_deg (n, 3)) on the grid from now for duration_s, the start included."""
    n = int(round(duration_s / H))
    t = [phys.t_s]
    q = [np.degrees(phys.q_rad)]
    for _ in range(n):
        q.append(np.degrees(phys.step(H)))
        t.append(phys.t_s)
    return np.array(t), np.array(q)


def underdamped_step(t, wn, zeta):
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2)."""
    wd = wn * math.sqrt(1 - zeta * zeta)
    return 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta * zeta)
                                         * np.sin(wd * t))


# ------------------------------------------------------------------------------ second order


@pytest.mark.parametrize("fn_hz, zeta", [(6.0, 0.5), (10.8, 0.75), (15.0, 0.3), (8.0, 0.9)])
def test_second_order_step_overshoot_and_peak_time(fn_hz, zeta):
    p = physics(servo(natural_hz=fn_hz, damping=zeta))
    assert not p.closed_form
    step_deg = 5.0
    p.command_angles(np.radians(HOME_DEG + [step_deg, 0.0, 0.0]))
    t, q = record(p, 0.6)
    y = q[:, 0] / step_deg
    wn = 2 * math.pi * fn_hz
    overshoot = math.exp(-zeta * math.pi / math.sqrt(1 - zeta * zeta))
    t_peak = math.pi / (wn * math.sqrt(1 - zeta * zeta))
    k = int(np.argmax(y))
    assert y[k] - 1 == pytest.approx(overshoot, rel=0.01)
    assert abs(t[k] - t_peak) <= H
    # exact (zero-order hold of a constant target) at every grid point, not just the peak
    np.testing.assert_allclose(y, underdamped_step(t, wn, zeta), atol=1e-9)
    # the other joints were not commanded: exactly still
    assert np.all(q[:, 1] == 90.0) and np.all(q[:, 2] == 0.0)


@pytest.mark.parametrize("plant", [servo(natural_hz=10.8, damping=0.75),
                                   servo(natural_hz=6.0, damping=0.5),
                                   servo(lag_s=0.03, backlash_deg=0.0, dead_time_s=0.0,
                                         natural_hz=None, deadband_us=0.0)])
def test_ramp_lags_by_the_equivalent_lag(plant):
    """A ramp target is followed at a constant delay: 2 zeta / wn for a second-order servo,
    tau for a first-order one (plant.equivalent_lag_s), plus half a grid step (the
    commands are a staircase, one step per grid point)."""
    p = physics(plant, servo(lag_s=0.021))     # servo 2 differs: the general path
    assert not p.closed_form
    rate_deg_s = 40.0
    lag = []
    for k in range(1200):                      # 0.6 s
        t = k * H
        p.command_angles(np.radians(HOME_DEG + [rate_deg_s * t, 0.0, 0.0]))
        q = np.degrees(p.step(H))[0]
        if t > 0.4:                              # settled: e^(-zeta wn 0.4) < 1e-4
            lag.append(p.t_s - q / rate_deg_s)
    lag = np.array(lag)
    assert lag.std() < 1e-5
    assert lag.mean() == pytest.approx(equivalent_lag_s(plant) + H / 2, abs=2e-5)


def test_servo_estimate_second_order_matches_the_analytic_step():
    """The host's estimate with a second-order response (period grid, firmware sample and
    hold): a setpoint written at 0 acts from the first period computed after it (20 ms),
    then follows the same closed form."""
    fn, zeta = 9.0, 0.6
    est = ServoEstimate(np.zeros(3), 0.0, delay_s=0.0, lag_s=0.02, natural_hz=fn, damping=zeta)
    est.set_period_grid(0.0, 0.02, transport_s=0.0)
    est.command(0.0, np.radians([5.0, -3.0, 0.0]))
    t = np.arange(0.0, 0.5, 0.0037)
    q = np.array([np.degrees(est.advance(ti)) for ti in t])
    y = np.where(t >= 0.02, underdamped_step(np.maximum(t - 0.02, 0.0), 2 * math.pi * fn, zeta),
                 0.0)
    np.testing.assert_allclose(q[:, 0], 5.0 * y, atol=1e-9)
    np.testing.assert_allclose(q[:, 1], -3.0 * y, atol=1e-9)
    assert est.equivalent_lag_s == pytest.approx(2 * zeta / (2 * math.pi * fn))


# ------------------------------------------------------------------------------ first order


def test_first_order_reaches_63_percent_at_its_lag():
    lags = (0.02, 0.03, 0.045)
    p = physics(*(servo(lag_s=tau) for tau in lags))
    assert not p.closed_form                     # three lags: the general path
    p.command_angles(np.radians(HOME_DEG + [5.0, -8.0, 2.0]))
    t, q = record(p, 0.3)
    y = (q - HOME_DEG) / np.array([5.0, -8.0, 2.0])
    for j, tau in enumerate(lags):
        k = int(round(tau / H))
        assert t[k] == pytest.approx(tau, abs=1e-12)
        assert y[k, j] == pytest.approx(1 - math.exp(-1), abs=1e-9)
        first = int(np.argmax(y[:, j] >= 1 - math.exp(-1) - 1e-12))
        assert abs(t[first] - tau) <= H
        np.testing.assert_allclose(y[:, j], 1 - np.exp(-t / tau), atol=1e-9)


def test_first_order_rate_limited_general_path_matches_the_closed_form():
    """One servo on the general path (the three lags differ) against the closed form
    lag_rate_limited of the nominal path: the grid clips each 0.5 ms step at v h, the closed
    form switches at |e| = v tau; they agree within 0.01 deg."""
    tau, rate = 0.03, 200.0
    p = physics(servo(lag_s=tau, rate_deg_s=rate), servo(lag_s=0.02), servo(lag_s=0.04))
    target = np.radians(HOME_DEG + [20.0, 0.0, 0.0])
    p.command_angles(target)
    t, q = record(p, 0.4)
    q0 = np.radians(HOME_DEG)
    v = np.radians([rate] * 3)
    ref = np.array([np.degrees(lag_rate_limited(q0, target, tau, v, ti)[0][0]) for ti in t])
    assert np.max(np.abs(q[:, 0] - ref)) < 0.01
    # saturated for (20 - v tau) / v = 70 ms: exactly the limit there
    k = int(round(0.05 / H))
    assert q[k, 0] == pytest.approx(rate * 0.05, abs=1e-9)


# ------------------------------------------------------------------------------ rate limit


@pytest.mark.parametrize("plant", [servo(natural_hz=10.8, damping=0.75, rate_deg_s=100.0),
                                   servo(lag_s=0.02, rate_deg_s=100.0, dead_time_s=0.001)])
def test_rate_limit_caps_the_slope(plant):
    p = physics(plant)
    assert not p.closed_form
    p.command_angles(np.radians(HOME_DEG + [20.0, 0.0, -20.0]))
    _, q = record(p, 0.6)
    slope = np.diff(q, axis=0) / H                          # deg/s
    assert np.max(np.abs(slope)) <= 100.0 * (1 + 1e-9)
    # it moves at the limit for most of the 0.2 s a 20 deg move takes at 100 deg/s
    at_limit = np.abs(slope[:, 0]) > 99.99
    assert 0.15 <= at_limit.sum() * H <= 0.2
    np.testing.assert_allclose(slope[at_limit, 0], 100.0, atol=1e-6)
    np.testing.assert_allclose(slope[at_limit, 2], -100.0, atol=1e-6)
    # and arrives
    assert q[-1, 0] == pytest.approx(20.0, abs=1e-3) and q[-1, 2] == pytest.approx(-20.0, abs=1e-3)


def test_reported_rate_is_the_limit_while_saturated():
    p = physics(servo(natural_hz=10.0, damping=0.7, rate_deg_s=150.0))
    p.command_angles(np.radians(HOME_DEG + [30.0, 0.0, 0.0]))
    p.step(0.1)
    assert np.degrees(p.q_dot_rad_s[0]) == pytest.approx(150.0)
    # at the limit after the first few ms of acceleration: just short of 150 deg/s * 0.1 s
    assert 14.0 < np.degrees(p.q_rad[0]) <= 15.0


# ------------------------------------------------------------------------------ dead time


@pytest.mark.parametrize("dead_s", [0.004, 0.0033, 0.0005])
def test_dead_time_shifts_the_response(dead_s):
    ref = physics(servo(natural_hz=10.8, damping=0.6))
    late = physics(servo(natural_hz=10.8, damping=0.6, dead_time_s=dead_s))
    for p in (ref, late):
        p.command_angles(np.radians(HOME_DEG + [5.0, 3.0, -4.0]))
    _, q_ref = record(ref, 0.3)
    _, q_late = record(late, 0.3)
    # a new target takes effect at the first grid point at or after the dead time
    shift = math.ceil(dead_s / H - 1e-9)
    assert shift * H - dead_s < H
    np.testing.assert_array_equal(q_late[:shift + 1], np.tile(HOME_DEG, (shift + 1, 1)))
    np.testing.assert_allclose(q_late[shift:], q_ref[:len(q_ref) - shift], atol=1e-12)


def test_dead_time_of_a_command_between_grid_points():
    """A command at t = 10.2 ms with a 4 ms dead time acts from the grid point at 14.5 ms:
    the response is the step response from 14.5 ms, at grid points and between them."""
    fn, zeta = 10.8, 0.6
    p = physics(servo(natural_hz=fn, damping=zeta, dead_time_s=0.004))
    p.step(0.0102)
    p.command_angles(np.radians(HOME_DEG + [5.0, 0.0, 0.0]))
    ts = np.concatenate([np.arange(0.0105, 0.0145, 0.0005) + 0.0002,
                         np.arange(0.015, 0.2, 0.0005), np.arange(0.015, 0.2, 0.0005) + 0.0003])
    ts.sort()
    q = np.array([np.degrees(p.advance_to(ti))[0] for ti in ts])
    assert np.all(q[ts < 0.0145] == 0.0)
    y = np.where(ts >= 0.0145, underdamped_step(np.maximum(ts - 0.0145, 0), 2 * math.pi * fn,
                                                zeta), 0.0)
    np.testing.assert_allclose(q, 5.0 * y, atol=1e-9)


@pytest.mark.parametrize("kind", ["first", "second"])
def test_state_right_after_a_command_is_on_the_grid_trajectory(kind):
    """Between the grid point a target takes effect at and the next one, the angle is the
    exact step from that grid point with the new target (what the grid itself computes one
    point later): a first-order 20 ms servo commanded at t = 10 ms has moved
    5 (1 - e^(-0.2 / 20)) = 0.050 deg at 10.2 ms; at 100 deg/s it may not show 0 there and
    0.05 deg 0.3 ms later (167 deg/s)."""
    if kind == "first":
        plant = servo(lag_s=0.02)
        ref = lambda dt: 5.0 * (1 - math.exp(-dt / 0.02))  # noqa: E731
    else:
        plant = servo(natural_hz=10.8, damping=0.6)
        ref = lambda dt: 5.0 * float(underdamped_step(dt, 2 * math.pi * 10.8, 0.6))  # noqa: E731
    p = physics(plant, servo(lag_s=0.03))                       # the general path
    p.advance_to(0.010)                                          # a grid point
    p.command_angles(np.radians(HOME_DEG + [5.0, 0.0, 0.0]))    # acts from 10 ms (no dead time)
    q_sub = np.degrees(p.advance_to(0.0102))[0]
    q_grid = np.degrees(p.advance_to(0.0105))[0]
    assert q_grid == pytest.approx(ref(0.0005), abs=1e-9)      # the grid: from 10 ms
    assert q_sub == pytest.approx(ref(0.0002), abs=1e-9)


# ------------------------------------------------------------------------------ backlash


def test_backlash_reversal_inside_the_play_does_not_move_the_output():
    play = 1.0
    p = physics(servo(lag_s=0.02, backlash_deg=play))
    assert not p.closed_form
    # forward 5 deg: the horn pushes the joint, which trails it by half the play
    p.command_angles(np.radians(HOME_DEG + [5.0, 0.0, -5.0]))
    p.step(0.8)
    q = np.degrees(p.q_rad)
    assert q[0] == pytest.approx(5.0 - play / 2, abs=1e-6)
    assert q[2] == pytest.approx(-5.0 + play / 2, abs=1e-6)
    assert q[1] == 90.0
    # back by 0.8 deg (< the play): the horn turns inside the gap, the joint does not move
    held = p.q_rad
    p.command_angles(np.radians(HOME_DEG + [4.2, 0.0, -4.2]))
    _, q_rev = record(p, 0.8)
    np.testing.assert_array_equal(q_rev, np.tile(np.degrees(held), (len(q_rev), 1)))
    # back to 3 deg: a 2 deg reversal moves the joint by 2 - play = 1 deg
    p.command_angles(np.radians(HOME_DEG + [3.0, 0.0, -3.0]))
    p.step(0.8)
    q = np.degrees(p.q_rad)
    assert q[0] == pytest.approx(3.0 + play / 2, abs=1e-6)
    assert q[2] == pytest.approx(-3.0 - play / 2, abs=1e-6)
    # forward again by 0.9 deg (< the play): still no motion
    held = p.q_rad
    p.command_angles(np.radians(HOME_DEG + [3.9, 0.0, -3.9]))
    _, q_fwd = record(p, 0.5)
    np.testing.assert_array_equal(q_fwd[-1], np.degrees(held))


def test_backlash_second_order_overshoot_is_taken_up_by_the_play():
    """A second-order horn overshoots by less than the play: the joint stops at the horn's
    peak minus half the play and stays there while the horn settles back."""
    fn, zeta, play, step = 10.0, 0.5, 0.5, 2.0
    p = physics(servo(natural_hz=fn, damping=zeta, backlash_deg=play))
    p.command_angles(np.radians(HOME_DEG + [step, 0.0, 0.0]))
    p.step(1.0)
    overshoot = math.exp(-zeta * math.pi / math.sqrt(1 - zeta * zeta))     # 16.3 %
    assert overshoot * step < play
    assert np.degrees(p.q_rad[0]) == pytest.approx(step * (1 + overshoot) - play / 2, abs=2e-4)


# ------------------------------------------------------------------------------ deadband


def test_deadband_on_the_general_path():
    band = 2.0
    p = physics(servo(lag_s=0.02, deadband_us=band, dead_time_s=0.001))
    assert not p.closed_form
    np.testing.assert_array_equal(p.pulse_us, [1500.0, 1500.0, 1500.0])
    # 1.5 us and exactly the band (inclusive): no move; 2.5 us: moves 0.25 deg
    p.command(np.array([1501.5, 1502.0, 1497.5]))
    np.testing.assert_array_equal(p.pulse_us, [1500.0, 1500.0, 1497.5])
    _, q = record(p, 0.5)
    assert np.all(q[:, 0] == 0.0) and np.all(q[:, 1] == 90.0)
    assert q[-1, 2] == pytest.approx(-0.25, abs=1e-9)
    # creeping by 1.5 us twice: the second leaves the band around the settling pulse, and the
    # servo jumps by the whole 3 us at once
    p.command(np.array([1501.5, 1501.5, 1496.0]))    # roll: 1.5 from its 1497.5
    p.step(0.3)
    assert np.degrees(p.q_rad[2]) == pytest.approx(-0.25, abs=1e-9)
    p.command(np.array([1503.0, 1503.0, 1494.5]))    # 3 us from 1500 / 1497.5: moves
    np.testing.assert_array_equal(p.pulse_us, [1503.0, 1503.0, 1494.5])
    p.step(0.5)
    np.testing.assert_allclose(np.degrees(p.q_rad), [0.3, 90.3, -0.55], atol=1e-6)


# ------------------------------------------------------------------------------ calibration


def test_true_scale_and_centre():
    """The servos' own pulse map: us_per_deg times the scale, centre plus the offset. At rest
    at home they hold the pulse of home through their true map; a config pulse lands where
    the true map puts it."""
    plants = (servo(scale=1.1, centre_offset_us=20.0, dead_time_s=0.001),
              servo(scale=0.9, centre_offset_us=-10.0),
              servo(scale=1.05, centre_offset_us=-15.0))
    p = physics(*plants, cfg=CFG_Q)
    np.testing.assert_allclose(p.pulse_us, [1520.0, 1490.0, 1485.0])
    np.testing.assert_allclose(np.degrees(p.q_rad), HOME_DEG)
    p.command_angles(np.radians(HOME_DEG + [5.0, 5.0, 0.0]))     # config: 1550, 1550, 1500
    np.testing.assert_allclose(p.commanded_us, [1550.0, 1550.0, 1500.0])
    p.step(1.0)
    expected = [(1550 - 1520) / 11.0, 90 + (1550 - 1490) / 9.0, (1500 - 1485) / 10.5]
    np.testing.assert_allclose(np.degrees(p.q_rad), expected, atol=1e-6)
    np.testing.assert_allclose(np.degrees(p.target_rad), expected, atol=1e-12)


# ------------------------------------------------------------------------------ exactness


def test_general_path_does_not_depend_on_how_time_is_split():
    plants = (servo(natural_hz=9.0, damping=0.6, rate_deg_s=300.0, backlash_deg=0.4,
                    dead_time_s=0.0023, deadband_us=1.0),
              servo(lag_s=0.025, rate_deg_s=200.0, backlash_deg=0.2, dead_time_s=0.001),
              servo(natural_hz=14.0, damping=0.85, rate_deg_s=500.0))
    a, b, c = (physics(*plants) for _ in range(3))
    rng = np.random.default_rng(5)
    for m in (a, b, c):
        m.command_angles(np.radians(HOME_DEG + [-25.0, 12.0, 8.0]))
    pred = a.q_at(0.137)
    a.step(0.137)
    for _ in range(137):
        b.step(0.001)
    cuts = np.sort(rng.uniform(0, 0.137, 40))
    for t in cuts:
        c.advance_to(float(t))
    c.advance_to(0.137)
    np.testing.assert_allclose(b.q_rad, a.q_rad, atol=1e-12)
    np.testing.assert_allclose(c.q_rad, a.q_rad, atol=1e-12)
    np.testing.assert_allclose(pred, a.q_rad, atol=1e-12)
    assert np.degrees(np.abs(a.q_rad - np.radians(HOME_DEG))).max() > 5     # it moved


# ------------------------------------------------------------------------------ transition


def expm(A: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (numpy has none)."""
    n = max(0, int(math.ceil(math.log2(max(np.abs(A).sum(axis=1).max(), 1e-300) / 0.25))))
    B = A / 2 ** n
    E = np.eye(len(A))
    term = np.eye(len(A))
    for k in range(1, 25):
        term = term @ B / k
        E = E + term
    for _ in range(n):
        E = E @ E
    return E


@pytest.mark.parametrize("zeta", [0.05, 0.3, 0.75, 0.999999, 1.0, 1.000001, 1.6, 4.0])
@pytest.mark.parametrize("fn_hz, h", [(10.8, 0.0005), (6.0, 0.02), (15.0, 0.137)])
def test_second_order_transition_is_the_matrix_exponential(zeta, fn_hz, h):
    wn = 2 * math.pi * fn_hz
    A = np.array([[0.0, 1.0], [-wn * wn, -2 * zeta * wn]])
    phi = np.array(second_order_transition(wn, zeta, h)).reshape(2, 2)
    E = expm(A * h)
    np.testing.assert_allclose(phi, E, rtol=1e-7, atol=1e-9 * np.abs(E).max())


def test_second_order_transition_analytic_responses():
    wn = 2 * math.pi * 8.0
    t = np.linspace(0.0, 0.4, 81)
    # underdamped (zeta 0.4): step e0 = 1 and rate v0 = 1 responses in closed form
    z = 0.4
    s, wd = z * wn, wn * math.sqrt(1 - z * z)
    phi = np.array([second_order_transition(wn, z, ti) for ti in t])
    np.testing.assert_allclose(phi[:, 0], np.exp(-s * t) * (np.cos(wd * t) + s / wd
                                                             * np.sin(wd * t)), atol=1e-12)
    np.testing.assert_allclose(phi[:, 2], -wn * wn / wd * np.exp(-s * t) * np.sin(wd * t),
                               atol=1e-9)
    np.testing.assert_allclose(phi[:, 1], np.exp(-s * t) * np.sin(wd * t) / wd, atol=1e-12)
    np.testing.assert_allclose(phi[:, 3], np.exp(-s * t) * (np.cos(wd * t) - s / wd
                                                             * np.sin(wd * t)), atol=1e-12)
    # critically damped: (1 + wn t) e^-wn t, t e^-wn t, ...
    phi = np.array([second_order_transition(wn, 1.0, ti) for ti in t])
    ex = np.exp(-wn * t)
    np.testing.assert_allclose(phi[:, 0], (1 + wn * t) * ex, atol=1e-12)
    np.testing.assert_allclose(phi[:, 1], t * ex, atol=1e-12)
    np.testing.assert_allclose(phi[:, 2], -wn * wn * t * ex, atol=1e-9)
    np.testing.assert_allclose(phi[:, 3], (1 - wn * t) * ex, atol=1e-12)
    # h <= 0: the identity; and the semigroup property phi(a + b) = phi(a) phi(b)
    assert second_order_transition(wn, 0.5, 0.0) == (1.0, 0.0, 0.0, 1.0)
    assert second_order_transition(wn, 0.5, -1.0) == (1.0, 0.0, 0.0, 1.0)
    for z in (0.3, 1.0, 2.5):
        pa = np.array(second_order_transition(wn, z, 0.013)).reshape(2, 2)
        pb = np.array(second_order_transition(wn, z, 0.029)).reshape(2, 2)
        pab = np.array(second_order_transition(wn, z, 0.042)).reshape(2, 2)
        np.testing.assert_allclose(pa @ pb, pab, atol=1e-12 * wn * wn)


def test_second_order_transition_ramp_tracking():
    """Stepping e = q - target with the transition while the target climbs a staircase of
    b h per step h: the classic ramp result, a steady lag of 2 zeta / wn (the equivalent
    lag of plant.equivalent_lag_s) plus the staircase's half step, at the ramp's rate."""
    wn, zeta, b, h = 2 * math.pi * 12.0, 0.7, 1.0, 0.001
    phi = second_order_transition(wn, zeta, h)
    q, v = 0.0, 0.0
    for k in range(2000):
        target = b * k * h
        e = q - target
        e, v = phi[0] * e + phi[1] * v, phi[2] * e + phi[3] * v
        q = target + e
    t = 2000 * h
    assert (b * t - q) / b == pytest.approx(2 * zeta / wn + h / 2, rel=1e-3)
    assert v == pytest.approx(b, rel=1e-3)
