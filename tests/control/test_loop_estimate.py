"""The online timing estimator by value (gimbal_vbac/control/loop_estimate.py, LoopEstimator).

It is fed what FeedforwardLaw feeds it (control/laws.py): per frame, ``observe(t_capture,
J^+ e)``; per setpoint written, ``commanded(t_act, q, rate)`` (t_act from the servo estimate
with the period grid: the write time plus the transport delay); every 0.25 s
``update(period_grid, lead_s)``.

The synthetic loop below is built here, independently of the estimator's replay: a hand
moving the base by a few smooth sines (0.3-1.3 Hz); setpoints written 1.5 ms after each
capture, the hand's motion plus a random correction of 0.3 deg RMS (what the law's
feedback adds: the 5-20 Hz content that tells the models apart), with the hand's rate for
the firmware to extrapolate; the firmware at 20 ms periods takes the latest setpoint
received 1 ms before a period starts, extrapolates it to the start (capped at 60 ms) and
holds it; the true servo follows that through a first-order lag or a second-order response
of KNOWN parameters; frames exposed at k / 45 s and stamped a KNOWN latency later. The
image error in joint space is J^+ e = q_true(t_exp) - q_hand(t_exp) (+ 0.01 deg of noise).
The estimator starts from the shipped model (22 ms latency, 20 ms lag) and must find the
truth.
"""

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Optional

import numpy as np
import pytest

from gimbal_vbac.control.loop_estimate import RESIDUAL_FIR, LoopEstimator
from gimbal_vbac.control.servo_estimate import second_order_transition

FPS = 45.0
PERIOD = 0.02
GRID = (0.0073, PERIOD)          # (a firmware period start, host seconds; period)
LEAD = 0.001
CAP = 0.060
PROC = 0.0015
HOME = np.radians([0.0, 90.0, 0.0])
GUESS = (0.022, 0.020)           # control.feedforward camera_latency_s, servo_lag_s as shipped
FINE_STEP = 0.05                 # the fine net's relative step (LoopEstimator.FINE_FACTORS)


@dataclass(frozen=True)
class Truth:
    latency_s: float
    lag_s: float = 0.02                      # first-order (natural_hz None)
    natural_hz: Optional[float] = None
    damping: float = 0.7

    @property
    def equivalent_lag_s(self) -> float:
        return self.lag_s if self.natural_hz is None else \
            2 * self.damping / (2 * math.pi * self.natural_hz)


@lru_cache(maxsize=None)
def loop_data(truth: Truth, seed: int = 0, duration_s: float = 8.0, still: bool = False,
              ripple_deg: float = 0.3, noise_deg: float = 0.01):
    """(observations [(t_capture, J^+ e)], setpoints [(t_act, q, rate)]) of a synthetic loop."""
    rng = np.random.default_rng(seed)
    amp = np.radians([[6.0, 2.0], [4.0, 1.5], [3.0, 1.0]])
    freq = np.array([[0.35, 1.1], [0.5, 0.8], [0.27, 1.3]])
    phase = rng.uniform(0, 2 * np.pi, (3, 2))

    def hand(t):                 # the joint angles that would cancel the base motion, rad
        return HOME + (amp * np.sin(2 * np.pi * freq * t + phase)).sum(axis=1)

    def hand_rate(t):
        return (amp * 2 * np.pi * freq * np.cos(2 * np.pi * freq * t + phase)).sum(axis=1)

    t_exp = np.arange(1, int(duration_s * FPS)) / FPS
    t_cap = t_exp + truth.latency_s
    t_write = t_cap + PROC
    setpoints = []
    for tw in t_write:
        if still:
            setpoints.append((float(tw), HOME.copy(), np.zeros(3)))
        else:
            q = hand(tw) + np.radians(ripple_deg) * rng.standard_normal(3)
            setpoints.append((float(tw), q, hand_rate(tw)))

    def held_target(t_p):
        """The firmware's pulse for the period starting at t_p."""
        i = int(np.searchsorted(t_write, t_p - LEAD + 1e-12, side="right")) - 1
        if i < 0:
            return HOME.copy()
        t_a, q, r = setpoints[i]
        return q + r * min(max(t_p - t_a, 0.0), CAP)

    wn = 2 * math.pi * truth.natural_hz if truth.natural_hz else None

    def respond(q, v, target, h):
        """The true servo over h seconds towards a constant target."""
        if wn is None:
            return target + (q - target) * math.exp(-h / truth.lag_s), v
        p00, p01, p10, p11 = second_order_transition(wn, truth.damping, h)
        e = q - target
        return target + p00 * e + p01 * v, p10 * e + p11 * v

    q, v, t = HOME.copy(), np.zeros(3), 0.0
    target = HOME.copy()
    t_p = GRID[0]
    obs = []
    j = 0
    while j < len(t_exp):
        if t_p <= t_exp[j]:                         # a period starts first
            q, v = respond(q, v, target, t_p - t)
            t, target = t_p, held_target(t_p)
            t_p += PERIOD
            continue
        q, v = respond(q, v, target, t_exp[j] - t)
        t = t_exp[j]
        y = q - hand(t) + np.radians(noise_deg) * rng.standard_normal(3)
        obs.append((float(t_cap[j]), y))
        j += 1
    return obs, setpoints


def feed(est: LoopEstimator, data, every_s: float = 0.25) -> list:
    """Replay the loop's calls in time order, as the law makes them; returns the estimate
    after each update."""
    obs, setpoints = data
    events = sorted([(t, 0, i) for i, (t, _) in enumerate(obs)]
                    + [(t, 1, i) for i, (t, _, _) in enumerate(setpoints)])
    t_next = every_s
    history = []
    for t, kind, i in events:
        if kind == 0:
            est.observe(*obs[i])
        else:
            est.commanded(*setpoints[i])
            if t >= t_next:                 # the law's background(), after a write
                t_next += every_s
                est.update(GRID, LEAD)
                history.append((t, est.latency_s, est.lag_s, est.second_order))
    return history


def estimate_for(truth: Truth, seed: int = 0, **kw) -> LoopEstimator:
    est = LoopEstimator(*GUESS)
    feed(est, loop_data(truth, seed, **kw))
    return est


# ------------------------------------------------------------------------------ recovery


@pytest.mark.parametrize("truth", [Truth(0.040, 0.035), Truth(0.015, 0.012), Truth(0.030, 0.020),
                                   Truth(0.022, 0.030)],
                         ids=lambda t: f"lat{t.latency_s * 1e3:g}ms-lag{t.lag_s * 1e3:g}ms")
def test_recovers_camera_latency_and_servo_lag(truth):
    est = estimate_for(truth)
    e = est.estimate()
    # within one step of the fine net (5 %) of the truth, first-order, and settled there
    assert e.camera_latency_s == pytest.approx(truth.latency_s, rel=FINE_STEP)
    assert e.servo_lag_s == pytest.approx(truth.lag_s, rel=FINE_STEP)
    assert e.servo_natural_hz is None and not est.second_order
    assert est.converged
    moved = (e.camera_latency_s, e.servo_lag_s) != GUESS
    assert e.updates >= 1 if moved else e.updates == 0
    # the truth was distinguishable: the estimate scores far better than the shipped model
    s = est.scores(GRID, np.array([GUESS[0], e.camera_latency_s]),
                   np.array([GUESS[1], e.servo_lag_s]), LEAD)
    if moved:
        assert s[1, 1, 0] < 0.5 * s[0, 0, 0]


def test_recovers_the_truth_at_its_scores_minimum():
    """On the truth's own data the score is lowest at the truth: a net that contains the true
    (latency, lag) has its minimum there, first-order: 10 % off in latency doubles it,
    10 % off in lag costs over 10 %, and at the truth only the measurement noise is left."""
    truth = Truth(0.040, 0.035)
    est = LoopEstimator(*GUESS)
    feed(est, loop_data(truth), every_s=1e9)        # data only, no update
    assert est.evaluations == 0
    lat = truth.latency_s * np.array([0.8, 0.9, 1.0, 1.1, 1.25])
    lag = truth.lag_s * np.array([0.8, 0.9, 1.0, 1.1, 1.25])
    s = est.scores(GRID, lat, lag, LEAD)
    assert s.shape == (5, 5, 2)
    j, k, f = np.unravel_index(int(np.argmin(s)), s.shape)
    assert (j, k, f) == (2, 2, 0)
    assert s[1, 2, 0] > 2 * s[2, 2, 0] and s[3, 2, 0] > 2 * s[2, 2, 0]
    assert s[2, 1, 0] > 1.1 * s[2, 2, 0] and s[2, 3, 0] > 1.1 * s[2, 2, 0]
    # the minimum is the measurement noise: 0.01 deg per sample through the residual filter
    noise_rad = math.radians(0.01) * math.sqrt(float(RESIDUAL_FIR @ RESIDUAL_FIR))
    assert s[2, 2, 0] == pytest.approx(noise_rad, rel=0.15)


@pytest.mark.parametrize("truth", [Truth(0.035, natural_hz=8.0), Truth(0.030, natural_hz=6.0),
                                   Truth(0.022, natural_hz=12.0)],
                         ids=lambda t: f"lat{t.latency_s * 1e3:g}ms-{t.natural_hz:g}Hz")
def test_second_order_plant_is_recognised(truth):
    """A second-order servo with the estimator's damping (0.7): the family flips to second
    order, and the natural frequency and the latency are found within the fine net's step."""
    est = estimate_for(truth)
    e = est.estimate()
    assert est.second_order
    assert e.servo_natural_hz == pytest.approx(truth.natural_hz, rel=FINE_STEP)
    assert e.servo_lag_s == pytest.approx(truth.equivalent_lag_s, rel=FINE_STEP)
    assert e.camera_latency_s == pytest.approx(truth.latency_s, rel=FINE_STEP)
    for j in range(3):
        assert est.joint_natural_hz(j) == pytest.approx(2 * 0.7 / est.lags_s[j] / (2 * math.pi))


@pytest.mark.parametrize("truth", [Truth(0.030, natural_hz=7.0, damping=0.5),
                                   Truth(0.040, natural_hz=9.0, damping=0.4)],
                         ids=["7Hz-zeta0.5", "9Hz-zeta0.4"])
def test_resonant_plant_chooses_second_order(truth):
    """A resonant servo (damping 0.4-0.5, below the candidates' 0.7): no model on the net is
    exact, but the second-order family wins clearly over every first-order candidate."""
    est = estimate_for(truth)
    assert est.second_order and est.natural_hz is not None
    lat = np.concatenate([LoopEstimator.BOX_LATENCIES_S,
                          est.latency_s * np.array(LoopEstimator.FINE_FACTORS)])
    lag = np.concatenate([LoopEstimator.BOX_LAGS_S, est.lag_s * np.array(LoopEstimator.FINE_FACTORS)])
    s = est.scores(GRID, np.unique(lat), np.unique(lag), LEAD)
    assert s[:, :, 0].min() > 1.2 * s[:, :, 1].min()


def test_first_order_plant_is_not_taken_for_second_order():
    est = estimate_for(Truth(0.030, 0.030))
    assert not est.second_order and est.natural_hz is None
    assert est.lag_s == pytest.approx(0.030, rel=FINE_STEP)


def test_recovers_a_long_latency_for_every_seed():
    """60 ms / 45 ms from the shipped 22 / 20 ms: a net of factors around the estimate alone
    settled at ~46 ms on seeds 1 and 4 (the next latencies of its net straddled a +-5 % valley);
    the fixed net over the box (LoopEstimator.BOX_LATENCIES_S) reaches the truth."""
    truth = Truth(0.060, 0.045)
    wrong = []
    for seed in range(12):
        e = estimate_for(truth, seed).estimate()
        if abs(e.camera_latency_s / truth.latency_s - 1) > FINE_STEP or \
                abs(e.servo_lag_s / truth.lag_s - 1) > 2 * FINE_STEP:
            wrong.append((seed, round(e.camera_latency_s, 4), round(e.servo_lag_s, 4)))
    assert wrong == []


# ------------------------------------------------------------------------------ persistence


def test_keeps_its_guess_when_the_data_cannot_tell():
    """The gimbal held still (constant setpoints): every candidate replays the same constant
    joints, so every model explains the image equally well; the estimate stays."""
    est = estimate_for(Truth(0.045, 0.035), still=True)
    assert est.evaluations >= 20
    assert (est.latency_s, est.lag_s, est.second_order) == (*GUESS, False)
    assert est.updates == 0 and est.converged
    assert est.contrast <= LoopEstimator.MIN_IMPROVEMENT


def test_no_update_without_grid_or_data():
    est = LoopEstimator(*GUESS)
    obs, setpoints = loop_data(Truth(0.040, 0.035))
    for o in obs[:29]:
        est.observe(*o)
    for c in setpoints[:29]:
        est.commanded(*c)
    assert not est.update(GRID, LEAD)                  # 29 frames < 30
    est.observe(*obs[29])
    assert not est.update(None, LEAD)                  # not synchronised: nothing to replay
    assert est.evaluations == 0


def fake_scores(best: tuple[float, float, int], contrast: float):
    """A score landscape: 1.0 everywhere but a narrow dip at ``best`` (latency, lag, family)
    with score 1 / (1 + contrast), so the best beats any model away from it by ``contrast``."""
    lat0, lag0, f0 = best

    def scores(grid, latencies_s, lags_s, lead_s=0.001, joint=None, data=None):
        d2 = np.log(latencies_s / lat0)[:, None] ** 2 + np.log(lags_s / lag0)[None, :] ** 2
        dip = np.where(d2 < 1e-6, 1.0 - 1.0 / (1.0 + contrast), 0.0)
        out = np.ones((len(latencies_s), len(lags_s), 2, 3))    # the same for each joint
        out[:, :, f0] -= dip[:, :, None]
        return out if joint is None else out[..., joint]
    return scores


@pytest.fixture
def primed():
    """An estimator holding enough (unused) data for update() to evaluate."""
    est = LoopEstimator(*GUESS)
    obs, setpoints = loop_data(Truth(0.040, 0.035))
    for o in obs[:40]:
        est.observe(*o)
    for c in setpoints[:40]:
        est.commanded(*c)
    return est


# on the box nets (the coarse pass)
ON_NET = (LoopEstimator.BOX_LATENCIES_S[7], LoopEstimator.BOX_LAGS_S[3], 1)


def test_an_improvement_below_min_improvement_does_not_move(primed, monkeypatch):
    monkeypatch.setattr(primed, "joint_scores", fake_scores(ON_NET, 0.07))
    for _ in range(3):
        assert primed.update(GRID, LEAD) is False
    assert (primed.latency_s, primed.lag_s, primed.second_order) == (*GUESS, False)
    assert primed.contrast == pytest.approx(0.07)
    assert primed.converged and primed.updates == 0 and primed.evaluations == 3


def test_a_clear_improvement_moves_on_its_second_proposal(primed, monkeypatch):
    monkeypatch.setattr(primed, "joint_scores", fake_scores(ON_NET, 0.09))
    assert primed.update(GRID, LEAD) is False          # proposed once: one window may lie
    assert (primed.latency_s, primed.lag_s) == GUESS and not primed.converged
    assert primed.update(GRID, LEAD) is True           # proposed twice running: adopted
    assert primed.latency_s == pytest.approx(ON_NET[0]) and primed.lag_s == pytest.approx(ON_NET[1])
    assert primed.second_order
    assert primed.natural_hz == pytest.approx(2 * 0.7 / ON_NET[1] / (2 * math.pi))
    assert primed.updates == 1 and primed.estimate().updates == 1
    # there now, the same landscape has nothing better: converged, stays
    assert primed.update(GRID, LEAD) is False and primed.converged
    assert primed.latency_s == pytest.approx(ON_NET[0])


def test_the_fine_pass_finds_a_best_off_the_coarse_net(primed, monkeypatch):
    # off the box nets: only on the fine net around ON_NET
    best = (ON_NET[0] * 1.05, ON_NET[1] * 0.95, 0)
    monkeypatch.setattr(primed, "joint_scores", _with_coarse_hint(fake_scores(best, 0.5), ON_NET))
    primed.update(GRID, LEAD)
    assert primed.update(GRID, LEAD) is True
    assert primed.latency_s == pytest.approx(best[0]) and primed.lag_s == pytest.approx(best[1])
    assert not primed.second_order


def _with_coarse_hint(scores, hint):
    """Add a shallow dip at ``hint`` (both families) so the coarse pass picks it; the fine pass
    around it then finds the real best."""
    def wrapped(grid, latencies_s, lags_s, lead_s=0.001, joint=None, data=None):
        s = scores(grid, latencies_s, lags_s, lead_s, joint)
        d2 = np.log(latencies_s / hint[0])[:, None] ** 2 + np.log(lags_s / hint[1])[None, :] ** 2
        s[d2 < 1e-6] -= 0.2
        return s
    return wrapped


def test_alternating_proposals_never_move(primed, monkeypatch):
    """Two windows favouring different models (41 vs 10 ms latency): neither is proposed twice
    running, so the estimate stays."""
    a = fake_scores(ON_NET, 0.5)
    b = fake_scores((LoopEstimator.BOX_LATENCIES_S[1], LoopEstimator.BOX_LAGS_S[0], 0), 0.5)
    for i in range(6):
        monkeypatch.setattr(primed, "joint_scores", a if i % 2 == 0 else b)
        assert primed.update(GRID, LEAD) is False
    assert (primed.latency_s, primed.lag_s) == GUESS and primed.updates == 0


def test_an_evaluation_without_improvement_clears_a_proposal(primed, monkeypatch):
    flat = fake_scores(ON_NET, 0.0)
    a = fake_scores(ON_NET, 0.5)
    for scores, moved in ((a, False), (flat, False), (a, False), (a, True)):
        monkeypatch.setattr(primed, "joint_scores", scores)
        assert primed.update(GRID, LEAD) is moved
    assert primed.latency_s == pytest.approx(ON_NET[0])


def test_reset_keeps_the_estimate_and_drops_the_history(primed, monkeypatch):
    monkeypatch.setattr(primed, "joint_scores", fake_scores(ON_NET, 0.5))
    primed.update(GRID, LEAD)
    primed.update(GRID, LEAD)
    primed.reset()
    assert primed.latency_s == pytest.approx(ON_NET[0]) and primed.second_order
    assert primed.update(GRID, LEAD) is False and primed.evaluations == 2   # no data: no eval


def test_command_history_stays_bounded_without_frames():
    """A mode drives for ten minutes at 45 Hz: no frame is observed, every write reported.
    The history keeps only the window plus a margin (it grew without bound before)."""
    est = LoopEstimator(0.022, 0.02)
    dt = 1.0 / 45
    for k in range(45 * 600):
        est.commanded(k * dt, np.zeros(3), np.zeros(3))
    span = est._cmds[-1][0] - est._cmds[0][0]
    keep = est.window_s + LoopEstimator.IDLE_HISTORY_MARGIN_S
    assert span <= keep + dt
    assert len(est._cmds) <= keep / dt + 2


def test_a_history_of_float_tuples_scores_as_one_of_arrays():
    """The hold law hands its vectors over as tuples of floats (kept as given, no copy);
    arrays are copied. Either way the candidates' scores are the same bits."""
    obs, setpoints = loop_data(Truth(0.040, 0.035))
    a, b = LoopEstimator(*GUESS), LoopEstimator(*GUESS)
    for t, y in obs:
        a.observe(t, np.asarray(y, float))
        b.observe(t, tuple(np.asarray(y, float).tolist()))
    for t, q, r in setpoints:
        a.commanded(t, np.asarray(q, float), np.asarray(r, float))
        b.commanded(t, tuple(np.asarray(q, float).tolist()), tuple(np.asarray(r, float).tolist()))
    lat, lag = np.array([0.02, 0.04, 0.06]), np.array([0.02, 0.035])
    sa, sb = a.scores(GRID, lat, lag, LEAD), b.scores(GRID, lat, lag, LEAD)
    assert sa is not None and np.array_equal(sa, sb)
    # an array handed over is copied: changing it afterwards changes nothing
    y = np.ones(3)
    a.observe(obs[-1][0] + 0.02, y)
    y[:] = 5.0
    assert np.array_equal(a._obs[-1][1], np.ones(3))


def test_an_evaluation_in_steps_is_one_update_on_a_snapshot():
    """The law runs an evaluation one scoring pass per frame (LoopEstimator.evaluation): each
    step scores once, frames arriving meanwhile do not enter it, and the result is the
    whole update's -- the same estimate, bit for bit."""
    obs, setpoints = loop_data(Truth(0.040, 0.035))
    whole, stepped = LoopEstimator(*GUESS), LoopEstimator(*GUESS)
    for est in (whole, stepped):
        for o in obs[:120]:
            est.observe(*o)
        for c in setpoints[:120]:
            est.commanded(*c)
    calls = []
    real = stepped.joint_scores

    def counted(*a, **kw):
        calls.append(kw.get("joint"))
        return real(*a, **kw)
    stepped.joint_scores = counted
    for _ in range(2):                      # a move needs two evaluations
        moved_whole = whole.update(GRID, LEAD)
        before = len(calls)
        steps = []
        for i, r in enumerate(stepped.evaluation(GRID, LEAD)):
            steps.append((len(calls) - before, r))
            if i == 0:                       # a frame arrives mid-evaluation: not scored
                stepped.observe(obs[130][0], np.zeros(3))
        whole.observe(obs[130][0], np.zeros(3))
        assert [r for _, r in steps][:-1] == [None] * (len(steps) - 1)
        assert steps[-1][1] == moved_whole
        # one scoring pass per step: the box nets, then one fine pass per joint
        assert [n for n, _ in steps] == [1, 2, 3, 4]
        assert calls[-4:] == [None, 0, 1, 2]
    assert moved_whole
    assert (stepped.delays_s, stepped.lags_s, stepped.orders) == \
        (whole.delays_s, whole.lags_s, whole.orders)
