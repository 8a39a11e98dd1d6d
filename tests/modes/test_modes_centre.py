"""Target centring by value: the PI law against a constantly turning base in the simulator
(render -> FeatureTracker -> TargetSelector -> CentreController -> servo physics, one frame
of latency), the target selection, loss, search and re-acquisition."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from gimbal_vbac.camera.model import load_calibration
from gimbal_vbac.config import SIM_CONFIG, load_config, replace_in
from gimbal_vbac.modes.centre import (CentreController, TargetError, TargetSelector,
                                      centre_error_px, centre_report)
from gimbal_vbac.sim.world import SimWorld
from gimbal_vbac.sim.motion import MotionProfile
from gimbal_vbac.vision.tracker import FeatureTracker

CFG = load_config(SIM_CONFIG)
CAM = load_calibration(CFG.calibration.file).scaled_to(CFG.camera.width, CFG.camera.height)
Q_HOME = np.radians(CFG.kinematics.home_deg)


class Turning(MotionProfile):
    """Base yawing at a constant rate from t = 0 (rad/s)."""

    name = "turning"

    def __init__(self, rate_rad_s):
        self.rate = rate_rad_s

    def angles(self, t_s):
        t = np.asarray(t_s, float)
        a = np.zeros(t.shape + (3,))
        r = np.zeros_like(a)
        a[..., 0] = self.rate * t
        r[..., 0] = self.rate
        return a, r


def run_turning(integral_gain, rate_deg_s=10.0, duration_s=5.0):
    """Centre a region around the principal point while the base turns; returns the true
    distance (px) of the region's centre from the principal point per frame."""
    cfg = replace_in(CFG, "modes.centre.integral_gain", integral_gain)
    world = SimWorld(cfg, profile=Turning(math.radians(rate_deg_s)))
    tracker = FeatureTracker.from_config(cfg, CAM)
    selector = TargetSelector(cfg, CAM)
    ctl = CentreController(cfg)
    servos = world.make_servos()
    ctl.reset(servos.q_rad, 0.0)
    dt = 1.0 / world.fps
    # a 80 px square centred on the principal point: its centre is the target point
    rect = (CAM.cx - 40, CAM.cy - 40, CAM.cx + 40, CAM.cy + 40)
    wMc = world.camera_pose(0.0, servos.q_rad)
    d, o = wMc[:3, 2], wMc[:3, 3]
    X = o + d * (world.scene.half_size_m - o[0]) / d[0]    # its world point, on the front wall
    pending = None
    t_log, err_px = [], []
    for k in range(int(round(duration_s * world.fps))):
        t = k * dt
        servos.advance_to(t)
        if pending is not None:             # computed from the previous frame: 1 frame latency
            servos.command_angles(pending)
        q = servos.q_rad
        img = world.render(t, q, index=k)
        track = tracker.update(img)
        if k == 0:
            selector.acquire(track, rect, img)
        out = ctl.step(selector.locate(track, img), t, dt)
        pending = out.q_cmd_rad
        px, _ = world.project_points(X[None], t, q)
        t_log.append(t)
        err_px.append(math.hypot(px[0, 0] - CAM.cx, px[0, 1] - CAM.cy))
    return np.array(t_log), np.array(err_px), ctl, selector


def test_integral_term_removes_the_lag_of_a_turning_base(capsys):
    rate = math.radians(10.0)
    t, e_p, ctl_p, _ = run_turning(0.0)
    _, e_pi, ctl_pi, sel = run_turning(CFG.modes.centre.integral_gain)
    steady = t >= t[-1] - 2.0
    rep_p = centre_report(e_p[steady])
    rep_pi = centre_report(e_pi[steady])
    predicted_p = CAM.fx * math.tan(rate / CFG.modes.centre.gain)      # w / lambda, in px
    with capsys.disabled():
        print(f"\n  base 10 deg/s, last 2 s: P {rep_p}, PI {rep_pi}; "
              f"w/lambda = {predicted_p:.1f} px")
    # P leaves w / lambda (plus what one frame of latency adds)
    assert rep_p["centre_error_px_rms"] == pytest.approx(predicted_p, rel=0.1)
    # PI: no steady-state error (sub-pixel: tracker noise and servo quantisation)
    assert rep_pi["centre_error_px_rms"] < 0.5
    assert ctl_pi.phase == "tracking" and sel.visible
    # the integral holds the joint rate that cancels the base (pan at -10 deg/s)
    assert ctl_pi.integral[0] != 0.0


def test_selector_region_point_and_offsets():
    rng = np.random.default_rng(3)
    px = rng.uniform(0, [640, 480], (300, 2))
    xy = CAM.undistort_points(px)
    ids = np.arange(100, 400)
    track = SimpleNamespace(ids=ids, xy_norm=xy, px=px)
    sel = TargetSelector(CFG, CAM)
    rect = (250.0, 180.0, 390.0, 300.0)
    p = sel.acquire(track, rect)
    inside = (px[:, 0] >= 250) & (px[:, 0] <= 390) & (px[:, 1] >= 180) & (px[:, 1] <= 300)
    assert sel.n_points == int(inside.sum()) >= 3
    assert np.allclose(p, CAM.undistort_points(np.array([[320.0, 240.0]]))[0])
    # the target moves by a shift; half its features die, new ones appear around it
    shift = np.array([0.02, -0.01])
    keep = inside & (np.arange(300) % 2 == 0)
    new_xy = p + shift + rng.uniform(-0.05, 0.05, (5, 2))
    track2 = SimpleNamespace(ids=np.r_[ids[keep], 500 + np.arange(5)],
                             xy_norm=np.r_[xy[keep] + shift, new_xy],
                             px=np.zeros((int(keep.sum()) + 5, 2)))
    est = sel.locate(track2)
    assert est.shape == (1, 2) and np.allclose(est[0], p + shift)      # exact: offsets kept
    assert sel.n_points == int(keep.sum()) + 5                         # the new ones adopted
    # all gone: lost
    gone = SimpleNamespace(ids=np.arange(900, 905), xy_norm=xy[:5], px=px[:5])
    assert sel.locate(gone) is None and not sel.visible


def test_selector_cluster_and_errors():
    px = np.array([[100.0, 100], [120, 110], [110, 130], [400, 300]])
    track = SimpleNamespace(ids=np.arange(4), xy_norm=CAM.undistort_points(px), px=px)
    sel = TargetSelector(CFG, CAM)
    p = sel.acquire(track)                       # no region: the whole cluster, its centroid
    assert np.allclose(p, track.xy_norm.mean(0)) and sel.n_points == 4
    with pytest.raises(TargetError, match="1 tracked features in the region, need"):
        sel.acquire(track, (390, 290, 410, 310))
    with pytest.raises(TargetError, match="rect_px: expected"):
        sel.acquire(track, (10, 10, 5, 20))


def test_lost_target_holds_then_returns_to_the_last_direction():
    cfg = replace_in(CFG, "modes.centre.search", "last_known")
    ctl = CentreController(cfg)
    ctl.reset(Q_HOME, 0.0)
    dt = 1 / 45
    target = np.array([[0.1, 0.05]])             # right of and below the centre
    ctl.step(target, 0.0, dt)
    q_dir = ctl.last_known_q_rad
    # pan right and tilt down bring the point to the centre: q_dir differs in q1, q2 only
    assert abs(q_dir[2] - Q_HOME[2]) < 1e-12 and np.hypot(*(q_dir - Q_HOME)[:2]) > 0.05
    q_after = ctl.q_cmd.copy()
    outs = [ctl.step(None, k * dt, dt) for k in range(1, 20)]      # lost for 0.42 s < 0.5 s
    assert ctl.phase == "lost" and all(np.allclose(o.q_cmd_rad, q_after) for o in outs)
    assert np.abs(np.array([o.q_dot_rad_s for o in outs])).max() == 0.0
    search = [ctl.step(None, k * dt, dt) for k in range(20, 400)]
    assert ctl.phase == "search"
    assert np.allclose(search[-1].q_cmd_rad[:2], q_dir[:2], atol=1e-9)
    # straight there at the search rate (20 deg/s), then still
    rates = np.degrees(np.hypot(*np.array([o.q_dot_rad_s[:2] for o in search]).T))
    assert rates.max() == pytest.approx(20.0) and rates[-1] == 0.0


def test_sweep_search_pans_around_the_last_direction():
    cfg = replace_in(replace_in(CFG, "modes.centre.search", "sweep"),
                     "modes.centre.sweep_amplitude_deg", 10.0)
    ctl = CentreController(cfg)
    ctl.reset(Q_HOME, 0.0)
    dt = 1 / 45
    ctl.step(np.array([[0.0, 0.0]]), 0.0, dt)
    pans, rates = [], []
    for k in range(1, 45 * 6):
        out = ctl.step(None, k * dt, dt)
        pans.append(math.degrees(out.q_cmd_rad[0]))
        rates.append(math.degrees(out.q_dot_rad_s[0]))
    pans, rates = np.array(pans), np.array(rates)
    assert pans.max() == pytest.approx(10.0, abs=1e-6) and pans.min() == pytest.approx(-10.0, abs=1e-6)
    assert np.abs(rates).max() == pytest.approx(20.0)
    # it turns round at both ends, more than once (rate sign changes while searching)
    moving = rates[rates != 0]
    assert np.count_nonzero(np.diff(np.sign(moving))) >= 2


def test_hold_search_never_moves():
    ctl = CentreController(CFG)                  # search: hold (default)
    ctl.reset(Q_HOME, 0.0)
    for k in range(200):
        out = ctl.step(None, k / 45, 1 / 45)
    assert np.allclose(out.q_cmd_rad, Q_HOME) and ctl.phase == "lost"


def test_roll_level_drives_q3_home_and_free_leaves_it():
    q0 = Q_HOME + np.radians([0, 0, 8.0])
    target = np.array([[0.0, 0.0]])
    level = CentreController(CFG)
    level.reset(q0, 0.0)
    free = CentreController(replace_in(CFG, "modes.centre.roll", "free"))
    free.reset(q0, 0.0)
    for k in range(90):
        a = level.step(target, k / 45, 1 / 45)
        b = free.step(target, k / 45, 1 / 45)
    assert abs(math.degrees(a.q_cmd_rad[2])) < 8.0 * math.exp(-3.0 * 2.0) * 1.1
    assert b.q_cmd_rad[2] == pytest.approx(q0[2])
    # a centred target does not ask pan/tilt to move while roll turns
    assert np.allclose(a.q_cmd_rad[:2], Q_HOME[:2], atol=1e-9)


def test_reacquire_by_template_after_all_features_died():
    world = SimWorld(CFG, profile="still")
    img = world.render(0.0, Q_HOME, index=1)
    tracker = FeatureTracker.from_config(CFG, CAM)
    track = tracker.update(img)
    sel = TargetSelector(CFG, CAM)
    rect = (CAM.cx - 50, CAM.cy - 50, CAM.cx + 50, CAM.cy + 50)
    p = sel.acquire(track, rect, img)
    # the camera turned by 3 deg while the target was out of sight; a fresh tracker sees it
    q = Q_HOME + np.radians([3.0, 0, 0])
    img2 = world.render(0.0, q, index=2)
    fresh = FeatureTracker.from_config(CFG, CAM).update(img2)
    # one tracker never reuses ids: give the fresh features ids the selector never saw
    track2 = SimpleNamespace(ids=fresh.ids + 100_000, xy_norm=fresh.xy_norm, px=fresh.px)
    assert sel.locate(track2) is None                                  # no image: lost
    est = sel.locate(track2, img2)
    assert est is not None and sel.visible
    # truth: where the target point is now (pan of 3 deg moves it by ~fx tan 3 deg)
    wMc = world.camera_pose(0.0, Q_HOME)
    dirn = wMc[:3, :3] @ np.r_[p, 1.0]
    X = wMc[:3, 3] + dirn * (world.scene.half_size_m - wMc[0, 3]) / dirn[0]
    px_true, _ = world.project_points(X[None], 0.0, q)
    px_est = CAM.project(est)
    assert np.hypot(*(px_est - px_true)[0]) < 3.0        # template found to the 2 px grid


def test_centre_report_and_pixel_error():
    assert centre_report([3.0, 4.0, np.nan])["centre_error_px_rms"] == pytest.approx(math.sqrt(12.5))
    assert centre_report(np.array([[3.0, 4.0]]))["centre_error_px_rms"] == pytest.approx(5.0)
    assert centre_report([np.nan])["centre_error_px_rms"] is None
    xy = CAM.undistort_points(np.array([[CAM.cx + 30.0, CAM.cy - 40.0]]))
    assert centre_error_px(CAM, xy)[0] == pytest.approx(50.0, abs=1e-6)


def test_controller_for_each_mode():
    from gimbal_vbac.modes import MODES, controller_for
    from gimbal_vbac.modes.dct import DctController
    from gimbal_vbac.modes.slew import SlewController

    assert MODES == ("hold", "centre", "slew", "dct", "follow")
    assert controller_for(CFG, CAM) is None                       # sim.yaml: mode hold
    assert controller_for(CFG, CAM, "follow") is None             # the hold law, moved s*
    assert isinstance(controller_for(CFG, CAM, "centre"), CentreController)
    assert isinstance(controller_for(CFG, CAM, "slew"), SlewController)
    assert isinstance(controller_for(CFG, CAM, "dct"), DctController)
    with pytest.raises(ValueError, match="mode: expected one of hold, centre, slew, dct, follow"):
        controller_for(CFG, CAM, "orbit")
    # point_px from the config is undistorted through the camera
    cfg = replace_in(CFG, "modes.centre.point_px", (CAM.cx + 100.0, CAM.cy))
    ctl = controller_for(cfg, CAM, "centre")
    assert CAM.project(ctl.point[None])[0] == pytest.approx([CAM.cx + 100.0, CAM.cy], abs=1e-6)


def test_roll_hold_keeps_the_view_roll_while_pan_and_tilt_centre():
    """With the loop's timing and the tracked view: the target's error goes to pan/tilt, the
    view's roll (about the target's line of sight) is fitted to the whole view's error, as
    the hold law would; 'level' ignores the view and brings q3 home."""
    from gimbal_vbac.control.disturbance import LoopTiming
    from gimbal_vbac.control.ibvs import interaction_matrix
    from gimbal_vbac.control.kinematics import so3_exp
    rng = np.random.default_rng(2)
    s_star = rng.uniform(-0.35, 0.35, (60, 2))
    # the camera rolled 1.5 deg and panned 2 deg since the reference (a static scene)
    R = so3_exp([0.0, math.radians(2.0), math.radians(1.5)])     # x_now ~ R^T x_ref
    xh = np.c_[s_star, np.ones(60)] @ R
    s = xh[:, :2] / xh[:, 2:]
    track = SimpleNamespace(locked=True, lost=False, n=60, xy_norm=s, xy_desired_norm=s_star)
    target = s[:8].mean(0, keepdims=True)            # some features' centroid, off-centre
    results = {}
    for roll in ("hold", "level"):
        cfg = replace_in(CFG, "modes.centre.roll", roll)
        ctl = CentreController(cfg)
        ctl.reset(Q_HOME, 0.0)
        timing = LoopTiming(0.0, Q_HOME.copy(), 0.05)
        ctl.step(target, 0.0, 1 / 45, timing, track)
        q_star = ctl.follower.q_star
        results[roll] = q_star - Q_HOME
        # either way the target lands on the set point (the principal point), to first order
        # (the damped inverse: within ~(mu / sigma)^2)
        c = target[0]
        L = interaction_matrix(c[None], CFG.control.depth_m)
        Jt = L @ ctl.wrist.camera_jacobian(Q_HOME)
        assert np.allclose(Jt @ (Q_HOME - q_star), c, rtol=1e-3)
    assert ctl.roll_held is False                    # 'level' does not use the view
    # 'hold': q3 turns back the 1.5 deg of roll (the camera's roll about its axis is q3 here)
    assert math.degrees(abs(results["hold"][2])) == pytest.approx(1.5, abs=0.15)
    # 'level': q3 stays near home (it moves toward home at roll_gain, from home: not at all)
    assert abs(math.degrees(results["level"][2])) < 0.05
