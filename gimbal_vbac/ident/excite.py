"""The excitation of one joint (pure; docs/identify.md, "What is excited").

Each setpoint is scheduled on the firmware's servo period grid: it takes effect at the start
of period ``period`` (counted from the joint's start) and is written half a period (plus the
firmware's 1 ms lead) before that, so that the transport delay, which the camera cannot
measure, never decides which period takes it. Offsets are in firmware ticks (0.5 us) from the
joint's start pulse, before the servo's direction (the firmware applies it).

The phases, amplitude A (``--amplitude-deg``):

``pre``        -A/2, -A: to the bottom of the staircase.
``stairs``     two cycles of four steps of A/2 up to +A and four down to -A, held 15-17
               periods each (the frames then sample each response at another phase). The
               first step after a change of direction takes up the backlash; the other
               twelve are *clean*: the delay, the servo response and the scale come from them.
``big``        -A -> +A -> -A: the largest steps, for the rate limit.
``deadband``   a clean step up, then 1-tick (0.5 us) steps every 5 periods: the servo moves
               only when the steps add up to more than its deadband.
``chirp``      a logarithmic sweep 0.5 -> 10 Hz about the start, amplitude min(A/2, V / (2 pi
               f)) (the speed limit V), a new setpoint every period: the validation of the
               whole model (delay, response, deadband, backlash).
``return``     back to the start pulse.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Setpoint", "ExcitationPlan", "plan_joint", "CHIRP_SPEED_DEG_S", "TICKS_PER_US"]

TICKS_PER_US = 2                 # firmware ticks per microsecond of pulse (PROTOCOL.md §3)
CHIRP_SPEED_DEG_S = 100.0        # the chirp's speed limit: the tracker follows 100 deg/s easily
CHIRP_F0_HZ, CHIRP_F1_HZ, CHIRP_S = 0.5, 10.0, 4.0
STEP_HOLDS = (15, 16, 17)        # periods a staircase level is held (20 ms periods: 0.30-0.34 s)
PRE_HOLD = 15
BIG_HOLD = 20
TICK_HOLD = 5                    # periods per deadband tick
DEADBAND_TICKS = 24              # 12 us: two jumps even for a 5 us deadband
RETURN_HOLD = 20


@dataclass(frozen=True)
class Setpoint:
    """One scheduled setpoint of the excited joint."""

    period: int                  # acts at the start of this period, counted from the joint's start
    ticks: int                   # offset from the start pulse, ticks (0.5 us), before direction
    phase: str                   # pre | stairs | big | deadband | chirp | return
    reversal: bool = False       # the motion changes direction with it (backlash taken up)


@dataclass(frozen=True)
class ExcitationPlan:
    setpoints: tuple[Setpoint, ...]
    periods: int                 # length of the plan (the last setpoint's hold included)
    step_ticks: int              # the staircase's step, ticks

    def duration_s(self, period_s: float) -> float:
        return self.periods * period_s


def plan_joint(amplitude_deg: float, us_per_deg: float, period_s: float) -> ExcitationPlan:
    """The schedule of one joint for amplitude A (deg of the config's scale)."""
    a = max(1, round(amplitude_deg * us_per_deg * TICKS_PER_US))      # A in ticks
    s = max(1, round(a / 2))                                          # the staircase step
    a = 2 * s
    out: list[Setpoint] = []
    n = 0
    last = 0
    direction = 0

    def put(ticks: int, hold: int, phase: str) -> None:
        nonlocal n, last, direction
        d = (ticks > last) - (ticks < last)
        rev = d != 0 and direction != 0 and d != direction
        out.append(Setpoint(n, ticks, phase, rev))
        if d:
            direction = d
        last = ticks
        n += hold

    put(-s, PRE_HOLD, "pre")
    put(-a, PRE_HOLD, "pre")
    k = 0
    for _ in range(2):
        for level in (-s, 0, s, a, s, 0, -s, -a):
            put(level, STEP_HOLDS[k % len(STEP_HOLDS)], "stairs")
            k += 1
    put(a, BIG_HOLD, "big")
    put(-a, BIG_HOLD, "big")
    put(-s, PRE_HOLD, "deadband")           # up: the play is taken up on the upper side
    for i in range(1, DEADBAND_TICKS + 1):
        put(-s + i, TICK_HOLD, "deadband")
    # the chirp about 0: one setpoint per period, faded in over its first 10 %
    n_chirp = max(1, round(CHIRP_S / period_s))
    k_ln = math.log(CHIRP_F1_HZ / CHIRP_F0_HZ) / CHIRP_S
    for i in range(n_chirp):
        t = i * period_s
        f = CHIRP_F0_HZ * math.exp(k_ln * t)
        phi = 2 * math.pi * CHIRP_F0_HZ * (math.exp(k_ln * t) - 1) / k_ln
        amp_deg = min(amplitude_deg / 2, CHIRP_SPEED_DEG_S / (2 * math.pi * f))
        fade = min(1.0, t / (0.1 * CHIRP_S))
        ticks = round(fade * amp_deg * us_per_deg * TICKS_PER_US * math.sin(phi))
        put(ticks, 1, "chirp")
    put(0, RETURN_HOLD, "return")
    return ExcitationPlan(tuple(out), n, s)
