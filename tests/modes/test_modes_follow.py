"""Pan-follow (modes/follow.py) and commanded attitudes (modes/attitude.py, the set_attitude
and set_follow commands), by values."""

import math

import numpy as np
import pytest

from gimbal_vbac.config import SIM_CONFIG, load_config, replace_in
from gimbal_vbac.modes.attitude import (AttitudeError, AttitudeKinematics, AttitudeMove,
                                        euler_to_matrix, matrix_to_euler, matrix_to_quaternion,
                                        quaternion_to_matrix)
from gimbal_vbac.modes.follow import FollowController, soft_deadband
from gimbal_vbac.service.commands import RequestError, validate_command
from gimbal_vbac.telemetry import CommandKind

CFG = load_config(SIM_CONFIG)
DT = 1.0 / 45.0


def test_attitude_at_home_is_identity_and_known_poses():
    kin = AttitudeKinematics(CFG)
    assert np.allclose(kin.attitude(np.radians(CFG.kinematics.home_deg)), np.eye(3), atol=1e-12)
    # pitch -20 (down), yaw 15 (right) is q1 = -15 (base z up: right is negative), q2 = 110
    R = euler_to_matrix(math.radians(15), math.radians(-20), 0.0)
    assert np.allclose(np.degrees(kin.joints_for_attitude(R)), (-15.0, 110.0, 0.0), atol=1e-9)
    # the roll joint rolls the image: +10 deg of q3 is roll +10 (to the right)
    e = np.degrees(matrix_to_euler(kin.attitude(np.radians([0.0, 90.0, 10.0]))))
    assert np.allclose(e, (0.0, 0.0, 10.0), atol=1e-9)


def test_joints_round_trip_and_out_of_range_is_refused():
    kin = AttitudeKinematics(CFG)
    rng = np.random.default_rng(5)
    lo, hi = CFG.kinematics.joint_lower_deg, CFG.kinematics.joint_upper_deg
    for _ in range(500):
        q = np.radians(rng.uniform(lo, hi))
        R = kin.attitude(q)
        assert np.allclose(kin.joints_for_attitude(R), q, atol=1e-9)
        assert np.allclose(quaternion_to_matrix(matrix_to_quaternion(R)), R, atol=1e-12)
    with pytest.raises(AttitudeError, match=r"pitch \(q2\) at 170.0 deg, outside its range \[15, 165\]"):
        kin.joints_for_attitude(euler_to_matrix(0.0, math.radians(-80), 0.0))
    with pytest.raises(AttitudeError, match=r"yaw \(q1\)"):
        kin.joints_for_attitude(euler_to_matrix(math.radians(120), 0.0, 0.0))


def test_attitude_move_follows_the_quintic_geodesic_and_ends_on_the_goal():
    mv = AttitudeMove(CFG)
    q0 = np.radians(CFG.kinematics.home_deg)
    R_goal = euler_to_matrix(math.radians(15), math.radians(-20), 0.0)
    T = mv.start(R_goal, q0, 0.0)
    # the geodesic's angle, timed like a slew: 15/8 angle / w_max vs sqrt(10/sqrt(3) angle / a)
    angle = math.acos((np.trace(R_goal) - 1) / 2)
    s = CFG.modes.slew
    expect = max(15 / 8 * angle / math.radians(s.max_rate_deg_s),
                 math.sqrt(10 / math.sqrt(3) * angle / math.radians(s.max_accel_deg_s2)),
                 s.min_duration_s)
    assert T == pytest.approx(expect)
    kin, t, qs = mv.kin, 0.0, []
    while not mv.done:
        out = mv.step(t, DT)
        qs.append(out.q_cmd_rad)
        t += DT
        assert t < T + 1.0
    # halfway (minus the lead) the attitude is halfway along the rotation
    mid = qs[int(round((T / 2 - s.lead_s) / DT))]
    ang_mid = math.degrees(math.acos((np.trace(kin.attitude(mid)) - 1) / 2))
    assert ang_mid == pytest.approx(math.degrees(angle) / 2, abs=0.6)
    assert np.allclose(np.degrees(qs[-1]), (-15.0, 110.0, 0.0), atol=1e-6)
    # joint steps stay bounded by the planned peak rate (15/8 angle / T), per frame
    dq = np.abs(np.diff(np.degrees(qs), axis=0)).max()
    assert dq <= 1.1 * 15 / 8 * math.degrees(angle) / T * DT * 1.5


def test_rate_move_stops_at_the_joint_limit():
    mv = AttitudeMove(CFG)
    mv.start_rates(np.radians([0.0, -60.0, 0.0]), np.radians(CFG.kinematics.home_deg), 0.0)
    t = 0.0
    for _ in range(200):                       # 4.4 s at 60 deg/s: past the -75 deg limit
        out = mv.step(t, DT)
        t += DT
    pitch = math.degrees(matrix_to_euler(mv.kin.attitude(out.q_cmd_rad))[1])
    assert -75.0 <= pitch < -73.6            # stopped within a frame's step of the limit
    assert math.degrees(out.q_cmd_rad[1]) <= 165.0


def test_set_attitude_and_set_follow_schemas():
    ok = validate_command(CommandKind.SET_ATTITUDE, {"yaw_deg": 15, "pitch_deg": -20}, CFG)
    assert ok == {"attitude_deg": (15.0, -20.0, 0.0)}
    r = validate_command(CommandKind.SET_ATTITUDE, {"pitch_rate_deg_s": 5,
                                                   "follow": {"yaw": "follow"}}, CFG)
    assert r == {"follow": {"yaw": "follow"}, "rates_deg_s": (0.0, 5.0, 0.0)}
    bad = [({"yaw_deg": 15}, "args.pitch_deg: missing required key"),
           ({"yaw_deg": 15, "pitch_deg": -80}, "needs joint pitch (q2) at 170.0 deg"),
           ({"yaw_deg": "x", "pitch_deg": 0}, "args.yaw_deg: expected an angle (deg)"),
           ({"yaw_deg": 0, "pitch_deg": 0, "yaw_rate_deg_s": 1}, "not both"),
           ({"yaw_rate_deg_s": 1e9}, "args.yaw_rate_deg_s: expected a rate"),
           ({"yaw_deg": 0, "pitch_deg": 0, "follow": {"yaw": "pan"}}, "args.follow.yaw"),
           ({"yaw_deg": 0, "pitch_deg": 0, "yw": 1}, "args.yw: unknown key")]
    for args, frag in bad:
        with pytest.raises(RequestError) as e:
            validate_command(CommandKind.SET_ATTITUDE, args, CFG)
        assert frag in str(e.value), (args, str(e.value))
    assert validate_command(CommandKind.SET_FOLLOW, {"yaw": "hold"}, CFG) == {"yaw": "hold"}
    with pytest.raises(RequestError, match="expected some of"):
        validate_command(CommandKind.SET_FOLLOW, {}, CFG)
    # the joint range is the running config's: a wider pitch joint takes -80
    wide = replace_in(CFG, "kinematics.joint_upper_deg", (90.0, 175.0, 90.0))
    assert validate_command(CommandKind.SET_ATTITUDE, {"yaw_deg": 0, "pitch_deg": -80}, wide)


def test_soft_deadband_is_continuous():
    e = np.linspace(-5, 5, 1001)
    d = soft_deadband(e, 2.0)
    assert np.all(d[np.abs(e) <= 2.0] == 0.0)
    assert np.allclose(d[e > 2.0], e[e > 2.0] - 2.0)
    assert np.abs(np.diff(d)).max() <= np.abs(np.diff(e)).max() + 1e-12


def _pan(rate_deg_s, duration_s, cfg=CFG):
    """A hand panning at a steady yaw rate, the hold law ideal (the joints cancel whatever
    the desired view does not follow): returns times, hand yaw, followed yaw, phi steps."""
    f = FollowController(cfg)
    q_home = np.radians(cfg.kinematics.home_deg)
    f.reset(q_home)
    t = np.arange(0.0, duration_s, DT)
    hand = np.radians(rate_deg_s) * t
    cam = np.zeros_like(t)                   # camera yaw in the world
    phi = np.zeros_like(t)
    x = np.array([[0.0, 0.0], [0.1, 0.0], [0.0, 0.1]])
    for k in range(1, t.size):
        q = q_home + np.array([cam[k - 1] - hand[k], 0.0, 0.0])   # joint = camera - hand
        f.desired(x, q, DT, (1, 0))
        phi[k] = f.phi_rad[0]
        cam[k] = phi[k]                      # the hold law puts the camera on the view
    return t, np.degrees(hand), np.degrees(cam), np.degrees(phi)


def test_steady_pan_lags_by_the_time_constant_plus_the_deadband():
    tau = CFG.control.follow.time_constant_s
    db = CFG.control.follow.deadband_deg
    w = 10.0
    t, hand, cam, _ = _pan(w, 10.0)
    lag_deg = hand[-1] - cam[-1]
    # (the model's joint sees the camera one frame late: w dt less)
    assert lag_deg == pytest.approx(db + w * (tau - DT), abs=1e-3)
    # as a delay: tau + deadband / rate
    assert lag_deg / w == pytest.approx(tau + db / w, abs=1.01 * DT)


def test_no_step_at_the_deadband_edge():
    """The follow starts from zero rate where the hand leaves the deadband: the followed
    angle changes by less than one firmware tick per frame around the edge."""
    tick_deg = 0.5 / CFG.servos[0].us_per_deg
    t, hand, cam, phi = _pan(10.0, 3.0)
    off = np.abs(cam - hand)
    edge = np.flatnonzero(off > CFG.control.follow.deadband_deg)[0]
    steps = np.diff(phi)
    # the first step past the edge is a fraction of a tick, and the per-frame step then
    # grows by less than a tick per frame (no jump in the setpoint's motion)
    first = steps[edge - 5:edge + 5][np.flatnonzero(steps[edge - 5:edge + 5])[0]]
    assert 0 < first < 0.25 * tick_deg, steps[edge - 5:edge + 5]
    assert np.abs(np.diff(steps[edge - 5:edge + 20])).max() < tick_deg


def test_held_axes_do_not_move_and_features_rotate_about_the_yaw_axis():
    f = FollowController(CFG)
    q_home = np.radians(CFG.kinematics.home_deg)
    f.reset(q_home)
    x = np.array([[0.0, 0.0], [0.2, -0.1], [-0.1, 0.15]])
    # the hand yawed 10 deg left: the yaw joint sits at -10 deg, pitch offset 5 (held)
    q = q_home + np.radians([-10.0, 5.0, 0.0])
    for _ in range(45):
        s = f.desired(x, q, DT, (1, 0))
    assert f.phi_rad[1] == 0.0 and f.phi_rad[2] == 0.0
    # the view turned left (yaw toward the hand): image content moves right, x grows
    assert np.all(s[:, 0] > x[:, 0])
    # ... by the followed angle about the camera's y axis (yaw at home is about -y_c)
    a = f.phi_rad[0]
    assert a > 0
    X = np.c_[x, np.ones(3)]
    Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    Xr = X @ Ry.T
    assert np.allclose(s, Xr[:, :2] / Xr[:, 2:], atol=1e-9)
    # a new tracker reference (taken where the view is) restarts from its own features
    s2 = f.desired(x, q_home, DT, (1, 1))
    assert np.allclose(s2, x)
