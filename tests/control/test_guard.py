"""The feed-forward guard by value: synthetic error streams with known answers.

TrialGuard sees only the squared image error (rad^2) per frame; each test feeds the error an
arm would leave and checks the arm the guard settles on, and when.
"""

import math

import pytest

from gimbal_vbac.control.guard import Arm, TimingModel, TrialGuard

FPS = 50.0
DT = 1.0 / FPS
FULL, RATE, NONE, PROP = range(4)
CONFIG = TimingModel(0.022, 0.020)
RIGHT = TimingModel(0.060, 0.030)          # the plant's true timing, unknown to the config


def run(guard, error_deg_of, t_end, t0=0.0, proposal=None, gaps=(), full_ok=True):
    """Feed ``error_deg_of(arm, t)`` (deg) each frame; return the (t, arm, why) changes."""
    changes = []
    t = t0
    while t < t_end:
        t += DT
        gap = any(a <= t < b for a, b in gaps)
        e = math.radians(error_deg_of(guard.arm, t))
        change = guard.step(t, e * e, DT, gap, proposal, full_ok)
        if change is not None:
            changes.append((t, change[0], change[1]))
    return changes


def by_level(errors_deg):
    return lambda arm, t: errors_deg[arm.level]


def test_climbs_to_the_full_level_after_the_first_trial_when_it_leaves_less_error():
    g = TrialGuard(RATE, CONFIG)
    changes = run(g, by_level({FULL: 0.2, RATE: 0.6, NONE: 1.0, PROP: 4.0}), 3.0)
    assert g.arm == g.incumbent == Arm(FULL, CONFIG)
    # tried after the warm-up and the wait (1 s), kept after the first trial (1 s)
    assert changes[0][0] == pytest.approx(TrialGuard.WAIT_S, abs=2 * DT)
    assert changes[0][2] == "trying it"
    assert changes[1][0] == pytest.approx(TrialGuard.WAIT_S + TrialGuard.FIRST_TRIAL_S, abs=2 * DT)
    assert changes[1][2].startswith("kept")
    assert len(changes) == 2                     # at the top: nothing more to try


def test_a_losing_trial_goes_back_and_the_next_try_waits_twice_as_long():
    g = TrialGuard(RATE, CONFIG)
    changes = run(g, by_level({FULL: 0.6, RATE: 0.5, NONE: 1.0, PROP: 4.0}), 30.0)
    assert g.incumbent == Arm(RATE, CONFIG)
    tries = [t for t, _, why in changes if why == "trying it"]
    backs = [t for t, _, why in changes if why.startswith("back")]
    assert len(backs) == len(tries) >= 3
    waits = [tries[i + 1] - backs[i] for i in range(len(tries) - 1)]
    for i, w in enumerate(waits):
        assert w == pytest.approx(TrialGuard.WAIT_S * 2 ** (i + 1), abs=2 * DT), waits
    # equal within the margin is a loss too: 0.55 vs 0.5 deg is not 10 % lower
    g2 = TrialGuard(RATE, CONFIG)
    run(g2, by_level({FULL: 0.46, RATE: 0.5, NONE: 1.0, PROP: 4.0}), 10.0)
    assert g2.incumbent.level == RATE


def test_a_trial_that_blows_up_ends_at_once():
    g = TrialGuard(RATE, CONFIG)
    changes = run(g, by_level({FULL: 5.0, RATE: 0.5, NONE: 1.0, PROP: 4.0}), 1.5)
    (t_try, _, _), (t_back, arm, why) = changes[:2]
    assert arm == Arm(RATE, CONFIG) and why.startswith("back: error")
    # 5 deg against 0.5 passes 3x within a few frames of the fast mean (0.15 s) once the
    # trial's own frames arrive (TRIAL_SETTLE_S), far short of the trial's second
    assert TrialGuard.TRIAL_SETTLE_S < t_back - t_try < TrialGuard.TRIAL_SETTLE_S + 0.05


def test_the_previous_arms_frames_do_not_end_a_trial():
    """The frames in flight when a trial begins show the old arm's error: a peak of 4 deg in
    them (against a 0.5 deg mean) is not the trial's, which then leaves less error and wins."""
    t_start = []

    def err(arm, t):
        if arm.level == FULL:
            if not t_start:
                t_start.append(t)
            return 4.0 if t - t_start[0] < 0.08 else 0.2
        return {RATE: 0.5, NONE: 1.0, PROP: 4.0}[arm.level]

    g = TrialGuard(RATE, CONFIG)
    changes = run(g, err, 3.0)
    assert [c[1] for c in changes] == [Arm(FULL, CONFIG), Arm(FULL, CONFIG)], changes
    assert changes[1][2].startswith("kept") and g.incumbent == Arm(FULL, CONFIG)


def test_an_incumbent_that_diverges_slowly_steps_down_its_mean_does_not_hide_it():
    def err(arm, t):
        if arm.level == FULL:                  # fine for 5 s, then grows 2 deg/s
            return 0.3 + max(0.0, t - 5.0) * 2.0
        return {RATE: 0.8, NONE: 1.5, PROP: 4.0}[arm.level]

    g = TrialGuard(FULL, CONFIG)
    changes = run(g, err, 9.0)
    t, arm, why = changes[0]
    assert arm == Arm(RATE, CONFIG) and "one level down" in why
    # the error passes max(6 x 0.3, 3) = 3 deg at t = 6.35 s; the fast mean lags ~0.15 s
    assert 6.3 < t < 6.8, t


def test_after_a_divergence_nothing_is_tried_again():
    """The rate level diverges at 3 s and steps down to none; the full level would leave less
    error, but once the plant has shown a divergence the guard stays (CLIMB_AFTER_DIVERGE)."""
    def err(arm, t):
        if arm.level == RATE:
            return 0.5 + max(0.0, t - 3.0) * 4.0
        return {FULL: 0.2, NONE: 1.5, PROP: 4.0}[arm.level]

    g = TrialGuard(RATE, CONFIG)
    g.WAIT_S = 100.0                           # no trial before the divergence
    changes = run(g, err, 4.0)
    assert [c[1] for c in changes] == [Arm(NONE, CONFIG)] and g.diverged
    g.WAIT_S = TrialGuard.WAIT_S
    assert run(g, err, 30.0, t0=4.0) == [] and g.incumbent == Arm(NONE, CONFIG)
    g.restart()                                # a new lock keeps it
    assert run(g, err, 40.0, t0=30.0) == []


def test_the_full_level_is_tried_only_when_the_law_says_its_timing_is_known():
    errors = by_level({FULL: 0.3, RATE: 0.8, NONE: 1.5, PROP: 4.0})
    g = TrialGuard(RATE, CONFIG)
    assert run(g, errors, 10.0, full_ok=False) == [] and g.incumbent == Arm(RATE, CONFIG)
    run(g, errors, 14.0, t0=10.0, full_ok=True)
    assert g.incumbent == Arm(FULL, CONFIG)


def test_an_ordinary_swing_of_the_error_is_not_a_divergence():
    # a good arm on a hand that moves harder at times: 0.1 deg calm, 0.6 deg hard
    def err(arm, t):
        base = 0.1 if int(t) % 4 < 2 else 0.6
        return base * (1.0 if arm.level == FULL else 3.0)

    g = TrialGuard(FULL, CONFIG)
    assert run(g, err, 20.0) == []


def test_the_estimators_timing_is_tried_and_kept_when_it_leaves_less_error():
    def err(arm, t):
        right = arm.model == RIGHT
        return {FULL: 0.3 if right else 2.0, RATE: 0.5 if right else 0.9}.get(arm.level, 4.0)

    g = TrialGuard(RATE, CONFIG)
    run(g, err, 12.0, proposal=RIGHT)
    assert g.incumbent == Arm(FULL, RIGHT)
    # a proposal within MODEL_REL of the arm's timing is not a candidate
    near = TimingModel(CONFIG.latency_s * (1 + TrialGuard.MODEL_REL / 2), CONFIG.lag_s)
    g2 = TrialGuard(FULL, CONFIG)
    assert run(g2, lambda arm, t: 0.3, 10.0, proposal=near) == []


def test_frames_after_a_gap_are_not_judged():
    g = TrialGuard(FULL, CONFIG)
    # the catching up after a stall: 10 deg for 0.5 s, flagged as a gap by the law
    changes = run(g, lambda arm, t: 10.0 if 3.0 <= t < 3.5 else 0.3, 6.0, gaps=[(3.0, 3.5)])
    assert changes == []
    g2 = TrialGuard(FULL, CONFIG)                 # the same burst unflagged: a step down
    changes = run(g2, lambda arm, t: 10.0 if 3.0 <= t < 3.5 else 0.3, 6.0)
    assert changes and changes[0][1].level == RATE


def test_restart_keeps_the_chosen_arm_and_measures_afresh():
    g = TrialGuard(RATE, CONFIG)
    run(g, by_level({FULL: 0.2, RATE: 0.6, NONE: 1.0, PROP: 4.0}), 3.0)
    assert g.incumbent.level == FULL
    g.restart()
    assert g.arm == Arm(FULL, CONFIG)
    # a new lock: no trial until the warm-up passed (nothing above FULL to try anyway), and
    # no emergency against a baseline of the previous lock
    assert run(g, lambda arm, t: 1.5, 3.4, t0=3.0) == []


def test_live_tuning_keeps_what_the_guard_has_learned():
    """set_feedforward while running (FeedforwardLaw.set_params): a gain or the filter alone
    leaves the guard as it is; a new timing model keeps the level and a divergence seen; the
    guard switched off runs the full level, switched on again starts at the rate level."""
    import dataclasses

    from gimbal_vbac.config import SIM_CONFIG, load_config
    from gimbal_vbac.control.laws import FeedforwardLaw

    cfg = load_config(SIM_CONFIG)
    ff = cfg.control.feedforward
    law = FeedforwardLaw(cfg)
    law.guard.incumbent = law.guard.arm = Arm(NONE, law.config_model)
    law.guard.diverged = True
    guard = law.guard
    law.set_params(dataclasses.replace(ff, correction_gain=25.0, filter_hz=3.0))
    assert law.guard is guard and law.correction_gain == 25.0
    assert law.disturbance.filter_hz == 3.0
    law.set_params(dataclasses.replace(ff, servo_lag_s=0.03))
    assert law.guard is not guard and law.guard.diverged
    assert law.guard.incumbent == Arm(NONE, TimingModel(ff.camera_latency_s, 0.03))
    law.set_params(dataclasses.replace(ff, servo_lag_s=0.03, guard=False))
    assert law.level == FeedforwardLaw.FULL
    law.set_params(dataclasses.replace(ff, servo_lag_s=0.03, guard=True))
    assert law.level == FeedforwardLaw.START_LEVEL and not law.guard.diverged


def test_live_tuning_keeps_a_plant_files_per_servo_model():
    """With a plant file's per-servo model running (set_timing_model), a gain change leaves
    the model and the guard as they are (it rebuilt both from the config's one-response
    model: the per-servo fit and its play were lost on every gain change)."""
    import dataclasses

    from gimbal_vbac.config import SIM_CONFIG, load_config
    from gimbal_vbac.control.laws import FeedforwardLaw
    from gimbal_vbac.control.servo_estimate import JointResponse

    cfg = load_config(SIM_CONFIG)
    ff = cfg.control.feedforward
    law = FeedforwardLaw(cfg)
    model = TimingModel.per_joint(0.03, (JointResponse(0.02, 9.0, 0.6, 0.001, 0.005),
                                         JointResponse(0.025), JointResponse(0.02, 12.0)))
    law.set_timing_model(model)
    guard = law.guard
    law.set_params(dataclasses.replace(ff, correction_gain=25.0))
    assert law.guard is guard and law.config_model == model and law.correction_gain == 25.0
    # the guard switched off and on keeps it too (the model, not the section's one response)
    law.set_params(dataclasses.replace(ff, correction_gain=25.0, guard=False))
    assert law.config_model == model and law.guard.arm.model == model
    law.set_params(dataclasses.replace(ff, correction_gain=25.0))
    assert law.config_model == model and law.guard.arm.model == model
    # an evaluation of the timing in progress is dropped with a new starting model
    law._evaluation = iter([None, None, True])
    law.estimator._pending = [(0.05, 0.02, False)] * 3
    law.set_timing_model(model)
    assert law._evaluation is None and law.estimator._pending == [None] * 3
    # a new timing from the operator replaces it
    law.set_params(dataclasses.replace(ff, servo_lag_s=0.03))
    assert law.config_model == TimingModel(ff.camera_latency_s, 0.03) and law.guard is not guard
