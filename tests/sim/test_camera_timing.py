"""The simulated camera's timing by value (gimbal_vbac/sim/camera.py, CameraTiming): delivery
jitter, late and dropped frames, auto-exposure steps, against the plant's numbers.

Frame k is exposed at k / fps; its capture stamp is latency + jitter (normal, clipped at
3 sigma) later, one frame period more when late; drops come in bursts of 1-5 frames; about
once a second the brightness gain steps by up to exposure_step. The statistics use enough
frames that each tolerance is >= 4 standard errors (derived at each assertion); the seeds
are fixed, so the tests are deterministic.
"""

import math

import numpy as np
import pytest

from gimbal_vbac.sim.camera import CameraTiming
from gimbal_vbac.sim.plant import CameraPlant

FPS = 45.0
T = 1.0 / FPS


def cam(latency_s=0.022, jitter_s=0.0, late=0.0, drop=0.0, exposure=0.0) -> CameraPlant:
    return CameraPlant(latency_s=latency_s, jitter_s=jitter_s, late_fraction=late,
                       drop_fraction=drop, exposure_step=exposure, noise_sigma=2.0)


def draw(plant: CameraPlant, n: int, seed: int = 1, fps: float = FPS):
    """(t_capture (n,), dropped (n,) bool, gain (n,)) of frames 0..n-1."""
    timing = CameraTiming(plant, fps, seed)
    out = [timing.next(k) for k in range(n)]
    t, d, g = zip(*out)
    return np.array(t), np.array(d, bool), np.array(g)


def delay(t: np.ndarray, plant: CameraPlant, fps: float = FPS) -> np.ndarray:
    """Capture stamp minus the nominal (exposure + latency), s."""
    return t - (np.arange(len(t)) / fps + plant.latency_s)


def bursts(dropped: np.ndarray) -> np.ndarray:
    """Lengths of the runs of dropped frames."""
    d = np.concatenate([[0], dropped.astype(int), [0]])
    starts = np.flatnonzero(np.diff(d) == 1)
    ends = np.flatnonzero(np.diff(d) == -1)
    return ends - starts


# ------------------------------------------------------------------------------ trivial


def test_ideal_camera_is_exactly_latency_after_exposure():
    p = cam(latency_s=0.0311)
    t, d, g = draw(p, 500)
    np.testing.assert_allclose(delay(t, p), 0.0, atol=1e-12)
    assert not d.any() and np.all(g == 1.0)


# ------------------------------------------------------------------------------ jitter


@pytest.mark.parametrize("sigma", [0.0002, 0.001, 0.005])
def test_jitter_spread_is_its_sigma_clipped_at_3_sigma(sigma):
    n = 20000
    p = cam(jitter_s=sigma)
    t, d, _ = draw(p, n, seed=3)
    j = delay(t, p)
    assert not d.any()
    # a normal clipped at +-3: std 0.9975 sigma (E[x^2; |x|<3] + 9 P(|x|>3)); the sample
    # std has relative standard error 1 / sqrt(2 n) = 0.5 %: 3 % is 6 of them
    assert j.std() == pytest.approx(0.9975 * sigma, rel=0.03)
    assert abs(j.mean()) < 4 * sigma / math.sqrt(n)
    # bounded at 3 sigma, and the clip is hit as often as a normal leaves +-3 (0.27 %)
    assert np.abs(j).max() <= 3 * sigma * (1 + 1e-9)
    clipped = np.mean(np.abs(j) >= 3 * sigma * (1 - 1e-9))
    assert clipped == pytest.approx(0.0027, abs=4 * math.sqrt(0.0027 / n))
    # frame to frame independent: lag-1 autocorrelation ~ 0 (standard error 1 / sqrt(n))
    r1 = np.corrcoef(j[:-1], j[1:])[0, 1]
    assert abs(r1) < 4 / math.sqrt(n)


def test_stamps_never_go_backwards_and_never_precede_exposure():
    """Jitter larger than the latency, and late frames: the driver delivers in order and a
    frame cannot be stamped before it is exposed."""
    p = cam(latency_s=0.002, jitter_s=0.004, late=0.2)
    t, _, _ = draw(p, 5000, seed=8)
    assert np.all(np.diff(t) > 0)
    assert np.all(t >= np.arange(len(t)) / FPS)
    # the floor is hit (the jitter reaches -3 sigma = -12 ms < -2 ms): some stamps sit exactly
    # on their exposure time
    assert np.sum(t == np.arange(len(t)) / FPS) > 100


# ------------------------------------------------------------------------------ late frames


@pytest.mark.parametrize("late", [0.001, 0.02, 0.2])
def test_late_fraction_is_binomial(late):
    n = 40000
    p = cam(late=late)                   # no jitter: a late frame is exactly one period late
    t, d, _ = draw(p, n, seed=11)
    x = delay(t, p)
    is_late = x > T / 2
    # the others are on time, or pushed back (in order) right behind a late one
    np.testing.assert_allclose(x[is_late], T, atol=1e-9)
    assert np.all(x[~is_late] < 1e-5)
    se = math.sqrt(late * (1 - late) / n)
    assert is_late.mean() == pytest.approx(late, abs=4 * se)
    assert not d.any()


def test_late_with_jitter_is_still_one_period_late():
    n = 40000
    p = cam(jitter_s=0.001, late=0.05)
    t, _, _ = draw(p, n, seed=12)
    x = delay(t, p)
    is_late = x > T / 2                              # 3 sigma = 3 ms << half a period
    assert is_late.mean() == pytest.approx(0.05, abs=4 * math.sqrt(0.05 * 0.95 / n))
    assert np.abs(x[is_late] - T).max() <= 0.003 * (1 + 1e-9)
    # the late frames carry the same jitter as the others
    assert (x[is_late] - T).std() == pytest.approx(0.001, rel=0.1)


# ------------------------------------------------------------------------------ drops


def drop_tolerance(fraction: float, n: int) -> float:
    """4 standard errors of the dropped fraction: bursts start at rate ~ f / 3 per frame
    (a Bernoulli count), each of uniform length 1-5 (mean 3, variance 2), so the count of
    dropped frames has variance ~ n a (var L + E[L]^2) = n a 11."""
    a = fraction / 3.0
    return 4.0 * math.sqrt(n * a * 11.0) / n


@pytest.mark.parametrize("drop", [0.001, 0.02])
def test_drop_fraction_and_bursts_inside_the_box(drop):
    n = 200000 if drop < 0.01 else 60000
    p = cam(drop=drop)
    t, d, _ = draw(p, n, seed=21)
    assert d.mean() == pytest.approx(drop, abs=drop_tolerance(drop, n))
    b = bursts(d)
    assert b.min() >= 1 and b.max() <= 5
    assert set(np.unique(b)) == {1, 2, 3, 4, 5}
    # lengths uniform on 1..5: mean 3 (standard error sqrt(2 / count))
    assert b.mean() == pytest.approx(3.0, abs=4 * math.sqrt(2.0 / len(b)))
    # a dropped frame still has its stamp (the clock runs on): stamps are the ideal ones
    np.testing.assert_allclose(delay(t, p), 0.0, atol=1e-12)


def test_drop_fraction_is_the_configured_fraction_at_large_values():
    n = 60000
    p = cam(drop=0.3)
    _, d, _ = draw(p, n, seed=22)
    assert d.mean() == pytest.approx(0.3, abs=drop_tolerance(0.3, n))


# ------------------------------------------------------------------------------ exposure


def test_exposure_steps_are_bounded_and_about_once_a_second():
    n = 45 * 400                                   # 400 s
    step = 0.01                                    # small: the gain stays off its clamp
    _, _, g = draw(cam(exposure=step), n, seed=31)
    rel = g[1:] / g[:-1] - 1.0
    changes = rel != 0.0
    assert np.abs(rel).max() <= step * (1 + 1e-9)
    # the gain stayed inside [0.7, 1.3] without touching it, so every AE event shows
    assert 0.7 < g.min() and g.max() < 1.3
    # events: Bernoulli(1 / fps) per frame, so ~1 per second (400 +- 4 * 20)
    p = 1.0 / FPS
    assert changes.sum() == pytest.approx(n * p, abs=4 * math.sqrt(n * p * (1 - p)))
    # step sizes uniform in +-step: mean |step| = step / 2, the extremes near +-step
    r = rel[changes]
    assert np.abs(r).mean() == pytest.approx(step / 2, abs=4 * step / math.sqrt(12 * len(r)))
    assert r.min() < -0.95 * step and r.max() > 0.95 * step
    assert abs(g[0] - 1.0) <= step                      # it starts at 1


def test_exposure_gain_is_clamped_to_0_7_1_3():
    n = 45 * 2000
    step = 0.09                                    # the box's largest: a random walk hits both
    _, _, g = draw(cam(exposure=step), n, seed=32)
    assert g.min() >= 0.7 and g.max() <= 1.3
    assert g.min() < 0.72 and g.max() > 1.28
    rel = g[1:] / g[:-1] - 1.0
    assert np.abs(rel).max() <= step * (1 + 1e-9)


def test_exposure_off_means_gain_1():
    _, _, g = draw(cam(jitter_s=0.001, late=0.01, drop=0.01), 5000, seed=33)
    assert np.all(g == 1.0)


# ------------------------------------------------------------------------------ determinism


def test_deterministic_per_seed_and_different_between_seeds():
    p = cam(jitter_s=0.002, late=0.02, drop=0.02, exposure=0.05)
    a = draw(p, 3000, seed=7)
    b = draw(p, 3000, seed=7)
    c = draw(p, 3000, seed=8)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])
    assert not np.array_equal(a[1], c[1])
    assert not np.array_equal(a[2], c[2])


def test_frames_are_drawn_in_order():
    timing = CameraTiming(cam(jitter_s=0.001), FPS, 1)
    timing.next(0)
    with pytest.raises(ValueError, match="expected frame 1, got 2"):
        timing.next(2)
    with pytest.raises(ValueError, match="expected frame 1, got 0"):
        timing.next(0)
