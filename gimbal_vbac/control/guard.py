"""The feed-forward law's guard: which prediction level and timing model to run.

Pure (no I/O, no clock): fed per frame the image error the running law leaves, it answers
with the arm to run next. The law (control/laws.py FeedforwardLaw) applies the answer; the
timing models it may try come from the online estimator (control/loop_estimate.py).
docs/control.md, "Robustness", has the design and the measured figures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

from .servo_estimate import JointResponse, exact_mean


@dataclass(frozen=True)
class TimingModel:
    """What the law assumes of the loop's timing: the camera latency (s) and the servo
    response (first-order ``lag_s``, or second-order ``natural_hz`` / ``damping``), the same
    for the three servos; or, ``joints`` given (three
    :class:`~gimbal_vbac.control.servo_estimate.JointResponse`: a plant file's per-servo fits,
    the online estimate), one response and one own delay per servo, ``lag_s`` and
    ``natural_hz`` then their means (for the comparisons and the log)."""

    latency_s: float
    lag_s: float
    natural_hz: Optional[float] = None
    damping: float = 0.75
    joints: Optional[tuple] = None

    @classmethod
    def of(cls, ff) -> "TimingModel":
        """The model a control.feedforward section (FeedForwardConfig) states."""
        return cls(ff.camera_latency_s, ff.servo_lag_s, ff.servo_natural_hz, ff.servo_damping)

    @classmethod
    def per_joint(cls, latency_s: float, joints) -> "TimingModel":
        """One response per servo (three JointResponse); the scalar fields their means."""
        joints = tuple(joints)
        fn = [j.natural_hz for j in joints if j.natural_hz]
        return cls(float(latency_s), exact_mean([j.equivalent_lag_s for j in joints]),
                   exact_mean(fn) if fn else None, exact_mean([j.damping for j in joints]),
                   joints)

    def responses(self) -> tuple:
        """The three JointResponse the servo model runs."""
        if self.joints is not None:
            return self.joints
        return (JointResponse(self.lag_s, self.natural_hz, self.damping),) * 3

    def apply(self, core) -> None:
        core.camera_latency_s = self.latency_s
        core.servo.set_joints(self.responses())

    def differs(self, other: "TimingModel", rel: float) -> bool:
        return (abs(self.latency_s / other.latency_s - 1) > rel
                or abs(self.lag_s / other.lag_s - 1) > rel
                or (self.natural_hz is None) != (other.natural_hz is None))

    def describe(self) -> str:
        def resp(j) -> str:
            return f"lag {j.lag_s * 1e3:.0f} ms" if j.natural_hz is None else \
                f"{j.natural_hz:.1f} Hz"
        if self.joints is None:
            return f"{self.latency_s * 1e3:.0f} ms/{resp(self)}"
        return f"{self.latency_s * 1e3:.0f} ms/" + ", ".join(
            f"{resp(j)} {j.delay_s * 1e3:+.0f} ms" for j in self.joints)


@dataclass(frozen=True)
class Arm:
    level: int
    model: TimingModel

    @property
    def key(self) -> tuple:
        """Arms this close count as one for the losses (proposals vary frame to frame)."""
        m = self.model
        return (self.level, round(m.latency_s / 0.002), round(m.lag_s / 0.002),
                m.natural_hz is None)

    def describe(self, levels) -> str:
        return f"{levels[self.level][0]} ({self.model.describe()})"


class TrialGuard:
    """Chooses the arm (prediction level, timing model) by the image error it measurably
    leaves: pure, fed one squared error (rad^2, |J^+ e|^2) per frame.

    The incumbent's error is a running mean (INCUMBENT_TAU_S). After WAIT_S at an arm (doubled
    for a candidate each time it lost, up to WAIT_MAX_S) a candidate is tried for TRIAL_S (the
    first after a lock, the climb to the full level, for FIRST_TRIAL_S): one level more
    aggressive (a trial of the full level is started only while the law says its timing is
    known, ``full_ok``; a full incumbent is not demoted when that changes, only by its error),
    or the estimator's timing when it differs from the arm's by more than MODEL_REL (when
    the law passes a proposal: FeedforwardLaw.TRY_ESTIMATED_TIMING). A trial's first
    TRIAL_SETTLE_S is not judged (frames in flight from the previous arm). It replaces the
    incumbent when its mean error is lower by MARGIN. Two
    emergencies, both only above EMERGENCY_FLOOR_RAD over FAST_TAU_S: a trial whose error
    exceeds TRIAL_RATIO times the incumbent's mean ends at once; an incumbent whose error
    exceeds DIVERGE_RATIO times its own best mean (since it became the incumbent), and
    DIVERGE_FLOOR_RAD, steps one level down -- a loop that diverges slowly drags its running
    mean up with it, its best mean stays. (The hand's motion makes a good arm's error vary
    about 3x between calm and hard seconds: DIVERGE_RATIO is above that.) After a step-down no
    candidate is tried again (CLIMB_AFTER_DIVERGE): the plant has shown it does not carry the
    level, and on the plant box a climb back was the likeliest way to lose the view.
    """

    INCUMBENT_TAU_S = 2.0
    FAST_TAU_S = 0.15
    WARMUP_S = 0.5
    FIRST_TRIAL_S = 1.0
    TRIAL_S = 2.0
    # A trial's first frames were exposed, or their setpoints written, before it began (the
    # loop's latency, ~50-70 ms): they are the previous arm's and are not judged. (Judged,
    # a peak of the previous arm's error ended the first trial on the nominal plant after
    # one frame, doubling the wait before the next.)
    TRIAL_SETTLE_S = 0.1
    WAIT_S = 1.0
    WAIT_MAX_S = 60.0
    MARGIN = 0.1
    MODEL_REL = 0.15
    TRIAL_RATIO = 3.0
    DIVERGE_RATIO = 6.0
    DIVERGE_FLOOR_RAD = math.radians(3.0)   # a calm start's best is noise: not a baseline
    EMERGENCY_FLOOR_RAD = math.radians(1.0)
    LOWEST = 3               # the last level: FeedforwardLaw.PROPORTIONAL

    def __init__(self, level: int, model: TimingModel):
        self.incumbent = Arm(level, model)
        self.arm = self.incumbent
        self._losses: dict[tuple, int] = {}
        self.diverged = False         # an incumbent diverged (and stepped down) since the start
        self.restart()

    # After a diverging incumbent stepped down, no more trials: on the plant box (docs/control.md,
    # "Robustness") every climb back (to the level that diverged, or a trial above the one
    # that held) risked another blow-up, and a blow-up that outlasts RECOVER loses the view.
    CLIMB_AFTER_DIVERGE = False

    def restart(self) -> None:
        """A new lock: measure afresh (the arm chosen so far stays)."""
        self.arm = self.incumbent
        self._first = True
        self._begin(None)

    def _begin(self, t: Optional[float], inc_err2: Optional[float] = None) -> None:
        self._t0 = t                      # since when the current arm runs
        self._inc = inc_err2              # incumbent's mean squared error
        self._best = None                 # ... its lowest since it became the incumbent
        self._fast = None                 # squared error over FAST_TAU_S
        self._trial_sum = 0.0
        self._trial_n = 0

    @staticmethod
    def _ema(old, x, dt, tau):
        return x if old is None else old + min(1.0, max(dt, 0.0) / tau) * (x - old)

    def step(self, t: float, err2: float, dt_s: float, gap: bool,
             proposal: Optional[TimingModel], full_ok: bool = True) -> Optional[tuple[Arm, str]]:
        """A frame: the arm change to make (new arm, why), or None. ``full_ok``: the timing
        is known well enough to try the full level (the law decides, from its estimator)."""
        if gap:                           # the catching up after missing frames: not judged
            self._fast = None
            return None
        if self._t0 is None:
            self._t0 = t
        trial = self.arm != self.incumbent
        if trial and t - self._t0 < self.TRIAL_SETTLE_S:
            return None
        self._fast = self._ema(self._fast, err2, dt_s, self.FAST_TAU_S)
        # (the first half second of an arm is the fit converging, no baseline yet)
        warm = t - self._t0 >= self.WARMUP_S
        if trial:
            self._trial_sum += err2
            self._trial_n += 1
        else:
            self._inc = self._ema(self._inc, err2, dt_s, self.INCUMBENT_TAU_S)
            if warm:
                self._best = self._inc if self._best is None else min(self._best, self._inc)
        if self._fast > self.EMERGENCY_FLOOR_RAD ** 2:
            fast_deg = math.degrees(math.sqrt(self._fast))
            if trial and self._fast > self.TRIAL_RATIO ** 2 * self._inc:
                return self._end_trial(t, False, f"error {fast_deg:.2f} deg, "
                                       f"{math.sqrt(self._fast / self._inc):.1f}x the incumbent's")
            if not trial and self._best is not None and self.arm.level < self.LOWEST \
                    and self._fast > max(self.DIVERGE_RATIO ** 2 * self._best,
                                         self.DIVERGE_FLOOR_RAD ** 2):
                why = (f"error {fast_deg:.2f} deg, {math.sqrt(self._fast / self._best):.1f}x "
                       f"its best: one level down")
                self._lost(self.arm)
                self.diverged = True
                self.incumbent = self.arm = Arm(self.arm.level + 1, self.arm.model)
                self._begin(t)
                return self.arm, why
        if trial:
            if t - self._t0 >= (self.FIRST_TRIAL_S if self._first else self.TRIAL_S):
                mean = self._trial_sum / max(self._trial_n, 1)
                won = mean < (1.0 - self.MARGIN) ** 2 * self._inc
                return self._end_trial(t, won, f"trial error {math.degrees(math.sqrt(mean)):.3f}"
                                       f" vs {math.degrees(math.sqrt(self._inc)):.3f} deg")
            return None
        if not warm or self._inc is None:
            return None
        cand = self._candidate(proposal, full_ok)
        if cand is None:
            return None
        wait = min(self.WAIT_S * 2 ** self._losses.get(cand.key, 0), self.WAIT_MAX_S)
        if t - self._t0 < wait:
            return None
        self.arm = cand
        self._t0, self._trial_sum, self._trial_n, self._fast = t, 0.0, 0, None
        return cand, "trying it"

    def _lost(self, arm: Arm) -> None:
        self._losses[arm.key] = self._losses.get(arm.key, 0) + 1

    def _candidate(self, proposal: Optional[TimingModel], full_ok: bool) -> Optional[Arm]:
        if self.diverged and not self.CLIMB_AFTER_DIVERGE:
            return None
        inc = self.incumbent
        options = []
        if inc.level > 1 or (inc.level == 1 and full_ok):
            options.append(Arm(inc.level - 1, inc.model))
        if proposal is not None and proposal.differs(inc.model, self.MODEL_REL):
            options.append(Arm(inc.level, proposal))
        if not options:
            return None
        # the one that lost least often (ties: the more aggressive level first)
        return min(options, key=lambda a: self._losses.get(a.key, 0))

    def _end_trial(self, t: float, won: bool, why: str) -> tuple[Arm, str]:
        tried = self.arm
        self._first = False
        if won:
            self.incumbent = tried
            self._begin(t, self._trial_sum / max(self._trial_n, 1))
            return self.arm, f"kept: {why}"
        self._lost(tried)
        self.arm = self.incumbent
        inc, best = self._inc, self._best
        self._begin(t, inc)
        self._best = best
        return self.arm, f"back: {why}"
