"""The learned predictor of the hand's motion (control/hand_predictor.py), by value."""

import math

import numpy as np
import pytest

from gimbal_vbac.control.disturbance import DisturbanceFit
from gimbal_vbac.control.hand_predictor import HandPredictor
from gimbal_vbac.sim.motion import Handheld

FPS = 45.0
T = 1.0 / FPS


def _run(signal, n, hp, fit=None, horizon_s=0.08, t0=0.0):
    """Feed n samples of signal(t) (rad, (3,)); return the predictor's and the quadratic's
    errors at horizon_s (rad, per sample once the predictor is ready and better)."""
    fit = fit or DisturbanceFit(5.0)          # the config's filter_hz: 0.1 s, 5 samples
    errs_hp, errs_quad = [], []
    for i in range(n):
        t = t0 + i * T
        x = signal(t)
        fit.update(x, t)
        hp.observe(x.tolist(), t, fit.floats())
        if hp.ready:
            truth = signal(t + horizon_s)
            q, _ = hp.predict([horizon_s] * 3)
            v, r, a = (np.array(z) for z in fit.floats())
            errs_hp.append(np.array(q) - truth)
            errs_quad.append(v + r * horizon_s + 0.5 * a * horizon_s ** 2 - truth)
        hp.learn()
    return np.array(errs_hp), np.array(errs_quad)


def test_predicts_the_hand_better_than_the_quadratic():
    """The simulator's hand (seed 3, noise-free): after 20 s, 80 ms ahead, the learned
    predictor's error is a fraction of the quadratic extrapolation's, and it says so."""
    hand = Handheld(3)
    hp = HandPredictor(T)
    e_hp, e_quad = _run(lambda t: hand.angles(t)[0], int(20 * FPS), hp)
    last = slice(-int(5 * FPS), None)                    # the last 5 s
    rms_hp = math.degrees(np.sqrt(np.mean(e_hp[last] ** 2)))
    rms_quad = math.degrees(np.sqrt(np.mean(e_quad[last] ** 2)))
    print(f"80 ms ahead: learned {rms_hp:.3f} deg RMS, quadratic {rms_quad:.3f} deg RMS")
    assert rms_hp < 0.3 * rms_quad and rms_quad > 0.1
    assert hp.better([0.08] * 3) == [True] * 3


def test_a_quadratic_motion_stays_with_the_quadratic():
    """Where the quadratic is exact (a constant acceleration, no noise), it stays the better
    one: the learned predictor is not used."""
    acc = np.array([0.3, -0.2, 0.1])                      # rad/s^2
    hp = HandPredictor(T)
    _run(lambda t: 0.5 * acc * t * t, int(6 * FPS), hp)
    assert hp.ready
    assert hp.better([0.08] * 3) == [False] * 3


def test_a_gap_restarts_the_regressor_and_keeps_what_was_learned():
    hand = Handheld(1)
    hp = HandPredictor(T)
    _run(lambda t: hand.angles(t)[0], int(4 * FPS), hp)
    assert hp.ready
    learned = hp._C.copy()
    t_gap = 4.0 + 0.2                                     # 9 frames missing
    hp.observe(hand.angles(t_gap)[0].tolist(), t_gap, None)
    assert not hp.ready and not any(hp.better([0.08] * 3))
    np.testing.assert_array_equal(hp._C, learned)
    for i in range(1, hp.taps + 1):
        t = t_gap + i * T
        hp.observe(hand.angles(t)[0].tolist(), t, None)
    assert hp.ready                                       # taps + 1 samples: predicts again
    hp.reset()
    assert not hp.ready and hp._C is None


def test_predict_interpolates_between_the_frames():
    """At whole frames the prediction is the direct predictor's; between them the quadratic
    through the neighbours, whose rate is its derivative."""
    hand = Handheld(2)
    hp = HandPredictor(T)
    n = int(4 * FPS)
    _run(lambda t: hand.angles(t)[0], n, hp)            # ends with learn(): prepared for
    hp.observe(hand.angles(n * T)[0].tolist(), n * T)    # this sample, the step's sums
    assert hp._prepared[0] == hp._count - 1
    x = np.array(hp._x)
    recent = x[-2::-1][:hp.taps] - x[-1]
    direct = np.einsum("pd,dpk->dk", recent, hp._C)       # (3, steps): offsets at k = 1..
    for k in (1, 2, 3):
        q, _ = hp.predict([k * T] * 3)
        np.testing.assert_allclose(q, x[-1] + direct[:, k - 1], rtol=0, atol=1e-15)
    fast = hp.predict([2.4 * T] * 3)
    hp._prepared = None              # the direct form: the same to round-off (the sums are
    slow = hp.predict([2.4 * T] * 3)                     # rearranged; rates are x 1/T)
    np.testing.assert_allclose(fast[0], slow[0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(fast[1], slow[1], rtol=0, atol=1e-12)
    h, dh = 2.4 * T, 1e-4                  # (a central difference: exact on a quadratic)
    (_, r), (q0, _), (q1, _) = (hp.predict([x] * 3) for x in (h, h - dh, h + dh))
    np.testing.assert_allclose(r, (np.array(q1) - q0) / (2 * dh), rtol=1e-6, atol=1e-12)


def test_bad_period_is_refused():
    with pytest.raises(ValueError, match="period_s must be > 0"):
        HandPredictor(0.0)


def test_frames_at_another_period_turn_it_off():
    """A camera delivering 40 fps against the configured 45: the k-frame predictors are not
    the horizons it is asked for, so it is not used (at 45 fps it is)."""
    hand = Handheld(3)
    for period, used in ((T, True), (1 / 40.0, False)):
        hp = HandPredictor(T)
        fit = DisturbanceFit(5.0)
        for i in range(int(20 / period)):
            t = i * period
            x = hand.angles(t)[0]
            fit.update(x, t)
            hp.observe(x.tolist(), t, fit.floats())
            hp.learn()
        assert hp.period_measured_s == pytest.approx(period, rel=1e-3)
        assert hp.better([0.08] * 3) == [used] * 3, period


def test_a_missing_frame_is_filled_in_and_learning_goes_on():
    """One frame in ten missing (dt = 2 T): the sample between is filled in on the line, the
    regressor carries on, the predictor learns and is used; four missing restart it."""
    hand = Handheld(3)
    hp = HandPredictor(T)
    fit = DisturbanceFit(5.0)
    for i in range(int(20 * FPS)):
        if i % 10 == 5:
            continue
        t = i * T
        x = hand.angles(t)[0]
        fit.update(x, t)
        hp.observe(x.tolist(), t, fit.floats())
        hp.learn()
    assert hp.restarts == 0 and hp.better([0.08] * 3) == [True] * 3
    t = (int(20 * FPS) + 4) * T
    hp.observe(hand.angles(t)[0].tolist(), t, None)
    assert hp.restarts == 1 and not hp.ready


def test_a_joint_that_never_moves_keeps_no_predictor_and_the_others_work():
    """Roll exactly still (its regressor all zeros): no NaN, roll stays with the quadratic,
    yaw and pitch use the learned predictor; a non-finite sample restarts, not poisons."""
    hand = Handheld(3)
    hp = HandPredictor(T)
    sig = lambda t: hand.angles(t)[0] * np.array([1.0, 1.0, 0.0])   # noqa: E731
    _run(sig, int(20 * FPS), hp)
    assert np.isfinite(hp._C).all() and not hp._C[2].any()
    assert hp.better([0.08] * 3) == [True, True, False]
    n = hp.restarts
    hp.observe([math.nan, 0.0, 0.0], 20.0, None)
    assert hp.restarts == n + 1 and np.isfinite(hp._G).all()


def test_horizons_beyond_what_was_learned_are_left_to_the_quadratic():
    hand = Handheld(3)
    hp = HandPredictor(T)
    _run(lambda t: hand.angles(t)[0], int(20 * FPS), hp)
    assert hp.better([6 * T, 6.4 * T, 0.3]) == [True, True, False]


def test_jittered_frame_stamps_keep_it_learning():
    """Frame stamps jittered by up to +-20 % of a period each (the intervals by up to 40 %,
    as on the plant box): each is one frame on, the regressor never restarts, the predictor
    is learned and scored, and used where it stays the better one (here yaw and roll: on
    uneven stamps the quadratic, on the true times, can win)."""
    hand = Handheld(3)
    hp = HandPredictor(T)
    fit = DisturbanceFit(5.0)
    rng = np.random.default_rng(7)
    for i in range(int(20 * FPS)):
        t = (i + rng.uniform(-0.2, 0.2)) * T
        x = hand.angles(t)[0]
        fit.update(x, t)
        hp.observe(x.tolist(), t, fit.floats())
        hp.learn()
    assert hp.restarts == 0 and hp.ready and hp._n_scored > 100
    assert any(hp.better([0.08] * 3))
