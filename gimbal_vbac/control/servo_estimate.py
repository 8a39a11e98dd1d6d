"""The host's estimate of where the servos are (pure; no feedback exists on hobby servos).

The joint angles the control law uses for the Jacobian and the feed-forward come from the
setpoints sent: the firmware samples the latest setpoint once per servo period and the servo
follows with a first-order lag (docs/link.md). Angles in rad, rates in rad/s, times in s on
the controller clock.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np

__all__ = ["ServoEstimate", "JointResponse", "second_order_transition", "exact_mean"]


@dataclass(frozen=True)
class JointResponse:
    """How one servo follows its pulse: first order with ``lag_s`` (``natural_hz`` None), or
    second order (``natural_hz`` Hz, ``damping``); and ``delay_s``, this joint's own delay
    beyond the camera latency the law assumes (s; the servo's dead time, or where its measured
    delay differs from the mean); ``backlash_rad``, the play between the horn (what the
    response moves) and the joint (what the camera sees: it moves only when the horn pushes
    it). The three servos of one gimbal differ (the plant box draws each on its own: 6-15
    Hz), so the model is per joint."""

    lag_s: float
    natural_hz: Optional[float] = None
    damping: float = 0.75
    delay_s: float = 0.0
    backlash_rad: float = 0.0       # total play between the horn and the camera stage

    @property
    def equivalent_lag_s(self) -> float:
        """The small-signal lag (2 zeta / wn when second-order)."""
        return 2.0 * self.damping / (2.0 * math.pi * self.natural_hz) if self.natural_hz \
            else self.lag_s


def second_order_transition(wn: float, zeta: float, h: float) -> tuple[float, float, float, float]:
    """exp(A h) of e'' = -wn^2 e - 2 zeta wn e' as (phi00, phi01, phi10, phi11): the exact
    zero-order-hold step of a second-order servo over h seconds (closed forms per damping
    case: numpy has no expm, and this runs on floats in the hot loop)."""
    if h <= 0:
        return (1.0, 0.0, 0.0, 1.0)
    s = zeta * wn
    if abs(zeta - 1.0) < 1e-9:                      # critically damped
        ex = math.exp(-wn * h)
        return (ex * (1 + wn * h), ex * h, -wn * wn * h * ex, ex * (1 - wn * h))
    if zeta < 1.0:
        wd = wn * math.sqrt(1.0 - zeta * zeta)
        ex = math.exp(-s * h)
        c, sn = math.cos(wd * h), math.sin(wd * h)
        return (ex * (c + s / wd * sn), ex * sn / wd, -ex * wn * wn / wd * sn,
                ex * (c - s / wd * sn))
    r = wn * math.sqrt(zeta * zeta - 1.0)
    l1, l2 = -s + r, -s - r
    e1, e2 = math.exp(l1 * h), math.exp(l2 * h)
    d = l1 - l2
    return ((l1 * e2 - l2 * e1) / d, (e1 - e2) / d, l1 * l2 * (e2 - e1) / d,
            (l1 * e1 - l2 * e2) / d)


def exact_mean(values) -> float:
    """The mean, exactly the value when all are equal (sum / n is not, in floating point)."""
    first = values[0]
    return first if all(v == first for v in values) else sum(values) / len(values)


def _lag_transition(h: float, tau: float) -> tuple:
    """A first-order lag's step over h seconds as a second-order transition (phi00, 0, 0, 0):
    the rate is not a state."""
    return (math.exp(-h / tau) if tau > 0 else 0.0, 0.0, 0.0, 0.0)


def _lag_step(x: float, r: float, b: float, h: float, tau: float) -> float:
    """A first-order lag (time constant tau, s) from x over h seconds, following the ramp
    r + b t (b 0: a step to r)."""
    if tau <= 0:
        return r + b * h
    a = math.exp(-h / tau)
    return r + b * (h - tau) + (x - r + b * tau) * a


def _floats3(x) -> tuple:
    """3 joint values as a tuple of floats (a float64 (3,) array, the core's case, directly)."""
    if isinstance(x, np.ndarray) and x.dtype == np.float64 and x.shape == (3,):
        return tuple(x.tolist())
    return tuple(np.asarray(x, dtype=float).reshape(3).tolist())


class ServoEstimate:
    """Host-side estimate of the true joint angles from the setpoints sent (no feedback exists).

    Without the firmware's period grid, a setpoint (q, rate) written at t_w acts from
    t_w + ``delay_s`` (transport plus half a servo period, the average) and the firmware
    extrapolates it as q + rate * min(t - t_act, cap) (PROTOCOL.md, SET_TARGETS). With the
    grid (:meth:`set_period_grid`, from the clock sync, with the firmware's own period), the
    model is the firmware's: at each period start the pulse is the latest setpoint received
    ``lead_s`` (1 ms) before it, extrapolated to that start, held for the period (PROTOCOL.md
    §5). Either way the joint follows the target with a first-order lag ``lag_s``,
    propagated exactly. A short history lets the control law ask where the joints were when
    a frame was exposed.
    """

    def __init__(self, q0_rad: np.ndarray, t0_s: float, delay_s: float, lag_s: float,
                 extrapolation_cap_s: float = 0.060, history_s: float = 1.0,
                 lead_s: float = 0.001, natural_hz: float | None = None, damping: float = 0.75):
        self.delay_s = float(delay_s)
        # per joint (JointResponse): the config states one response for the three servos, a
        # plant file or the online estimate one each (set_joints)
        self.set_joints((JointResponse(float(lag_s), natural_hz, float(damping)),) * 3)
        self.cap_s = float(extrapolation_cap_s)
        self.lead_s = float(lead_s)       # the firmware computes a pulse this long before it
        self._history_s = history_s
        self._grid: tuple[float, float] | None = None   # (host time of a period start, period)
        self.transport_s = 0.0
        self.reset(q0_rad, t0_s)

    def set_period_grid(self, t_period_start_s: float, period_s: float, transport_s: float) -> None:
        """Model the firmware's sample-and-hold: periods start at t_period_start_s + k
        period_s (the firmware's frame period, host seconds)."""
        self._grid = (float(t_period_start_s), float(period_s))
        self.transport_s = float(transport_s)

    def clear_period_grid(self) -> None:
        self._grid = None

    def write_holdoff_s(self, t_write_s: float, margin_s: float) -> float:
        """How long to wait before writing a setpoint at ``t_write_s`` so that it reaches the
        firmware (``transport_s`` later) at least ``margin_s`` away from the instant the
        firmware computes a pulse (``lead_s`` before a period starts); 0 without the period
        grid. Why: a setpoint that arrives within the transport's jitter and the clock sync's
        error of that instant makes this pulse or the next one, and the model cannot know
        which -- a whole period of timing error for that pulse (measured: 0.5 ms of
        transport unmodelled put spikes of 0.7 deg into the servo estimate on one frame
        phase in nine, and the timing estimate settled on a wrong model). Waiting past the
        instant makes it the next pulse for certain; on average 2 margin / period of the
        setpoints wait, each less than 2 margin."""
        if self._grid is None or margin_s <= 0:
            return 0.0
        t0, period = self._grid
        # (a short servo period leaves no room for the margin: at most a quarter of it, so a
        # held setpoint lands half a period from the next instant)
        margin_s = min(margin_s, 0.25 * period)
        arrival = t_write_s + self.transport_s
        # the compute instant nearest the arrival
        k = round((arrival + self.lead_s - t0) / period)
        t_compute = t0 + k * period - self.lead_s
        if abs(arrival - t_compute) >= margin_s:
            return 0.0
        return t_compute + margin_s - arrival

    def set_joints(self, joints) -> None:
        """Each servo's response and own delay: three :class:`JointResponse`."""
        joints = tuple(joints)
        if len(joints) != 3:
            raise ValueError(f"expected 3 joint responses, got {len(joints)}")
        self.joints = tuple(JointResponse(float(j.lag_s),
                                          None if j.natural_hz is None else float(j.natural_hz),
                                          float(j.damping), float(j.delay_s),
                                          float(j.backlash_rad)) for j in joints)
        # half the play per joint (rad); None without play (the joints are the horns)
        half = tuple(0.5 * j.backlash_rad for j in self.joints)
        self._half_play = half if any(half) else None
        self._wn = tuple(2.0 * math.pi * j.natural_hz if j.natural_hz else 0.0
                         for j in self.joints)
        self._tau = tuple(j.lag_s for j in self.joints)
        self._any_second_order = any(self._wn)
        self.joint_delays_s = tuple(j.delay_s for j in self.joints)
        self._delayed = any(d != 0.0 for d in self.joint_delays_s)
        self.equivalent_lags_s = tuple(j.equivalent_lag_s for j in self.joints)
        self._phi_cache: dict[float, tuple] = {}

    def set_response(self, natural_hz: float | None, damping: float = 0.75) -> None:
        """The same response for the three servos: first-order with ``lag_s`` (natural_hz
        None), or second-order with this natural frequency (Hz) and damping ratio; the joints'
        own delays stay."""
        self.set_joints(replace(j, natural_hz=natural_hz, damping=float(damping))
                        for j in self.joints)

    @property
    def lag_s(self) -> float:
        """The first-order lag (s), the mean over the joints (setting it sets all three)."""
        return exact_mean(self._tau)

    @lag_s.setter
    def lag_s(self, value: float) -> None:
        self.set_joints(replace(j, lag_s=float(value)) for j in self.joints)

    @property
    def natural_hz(self) -> float | None:
        """The second-order joints' mean natural frequency (Hz); None when all are first order."""
        f = [j.natural_hz for j in self.joints if j.natural_hz]
        return exact_mean(f) if f else None

    @property
    def damping(self) -> float:
        return exact_mean([j.damping for j in self.joints])

    @property
    def equivalent_lag_s(self) -> float:
        """The responses' small-signal lag (2 zeta / wn when second-order), mean over the
        joints."""
        return exact_mean(self.equivalent_lags_s)

    @property
    def period_grid(self) -> tuple[float, float] | None:
        """(host time of a firmware period end, period) when synchronised, else None."""
        return self._grid

    # The state is kept as tuples of 3 floats, not arrays: every propagated segment is a few
    # operations per joint, where numpy's per-call cost (1-3 us) is most of the work
    # (advance + at + command, a frame's use: 27 -> 15 us without the period grid, 20 -> 15
    # us with it, measured standalone). Arrays at the interface.

    def reset(self, q_rad: np.ndarray, t_s: float) -> None:
        # the state: 3 horn angles, (second-order response) 3 rates, 3 joint angles (the
        # horns', centred in their play)
        q3 = tuple(np.asarray(q_rad, dtype=float).reshape(3).tolist())
        q = q3 + (0.0, 0.0, 0.0) + q3
        # commands: (t_act, q, rate, rate != 0); the first one is the state we start from
        self._cmds: deque[tuple[float, tuple, tuple, bool]] = deque(
            [(float(t_s), q, (0.0, 0.0, 0.0), False)])
        self._t = float(t_s)
        self._q = q
        self._samples: deque[tuple[float, tuple]] = deque([(self._t, q)])

    def command(self, t_write_s: float, q_target_rad: np.ndarray,
                rate_rad_s: np.ndarray | None = None) -> float:
        """A setpoint (and optional extrapolation rate) was written to the link at ``t_write_s``.

        Stored with its activation time, which is returned: with the period grid, when the
        firmware receives it (it extrapolates from then); without, the average time it
        reaches the servo."""
        rate = (0.0, 0.0, 0.0) if rate_rad_s is None else _floats3(rate_rad_s)
        t_act = t_write_s + (self.transport_s if self._grid is not None else self.delay_s)
        # the link is FIFO: a later setpoint never acts before an earlier one (the times stay
        # sorted even when the clock sync switches the delay model; the searches rely on it)
        t_act = max(t_act, self._cmds[-1][0])
        q = _floats3(q_target_rad)
        self._cmds.append((t_act, q, rate, rate[0] != 0.0 or rate[1] != 0.0 or rate[2] != 0.0))
        return t_act

    @property
    def last_command(self) -> tuple:
        """The newest command as kept: (t_act, q, rate, moving), q and rate 3-tuples of floats
        (the reset's state has 9 entries in q)."""
        return self._cmds[-1]

    def _held_target(self, t_p: float) -> tuple:
        """Target of the pulse starting at t_p: the latest setpoint received by t_p - lead_s
        (when the firmware computes it), extrapolated to t_p (capped)."""
        t_act, q_c, (r0, r1, r2), _ = self._cmds[self._active_index(t_p - self.lead_s + 1e-9)]
        dt = min(max(t_p - t_act, 0.0), self.cap_s)
        return (q_c[0] + r0 * dt, q_c[1] + r1 * dt, q_c[2] + r2 * dt)

    def _active_index(self, t: float) -> int:
        """Index of the latest command active at ``t`` (0 if none is yet). Searched from the
        newest: the queries are at most a frame or two old, the history holds ~1 s."""
        cmds = self._cmds
        i = len(cmds) - 1
        while i > 0 and cmds[i][0] > t:
            i -= 1
        return i

    def _propagate(self, q: tuple, t: float, t_end: float) -> tuple:
        if self._grid is not None:
            return self._propagate_held(q, t, t_end)
        return self._propagate_continuous(q, t, t_end)

    # The propagation below is written out per joint (3 of them): a generator or zip per
    # segment cost more than the arithmetic (a frame's advance + at, with the law's float
    # queries: 14.2 -> 6.7 us, 16.3 -> 7.7 us with the period grid, measured interleaved
    # with the zip form in one process).

    def _propagate_held(self, q: tuple, t: float, t_end: float) -> tuple:
        t0, period = self._grid
        k = math.floor((t - t0) / period + 1e-9)          # period start at or before t
        x0, x1, x2, v0, v1, v2, p0, p1, p2 = q
        play = self._half_play
        while t < t_end:
            t_p = t0 + k * period
            seg_end = min(t_end, t_p + period)
            h0, h1, h2 = self._held_target(t_p)
            # exact step of each joint's response to the held pulse (zero-order hold), e = q -
            # held: second order e'' = -wn^2 e - 2 zeta wn e', or a first-order lag (its
            # transition (a, 0, 0, 0): the rate is not a state)
            (a00, a01, a10, a11), (b00, b01, b10, b11), (c00, c01, c10, c11) = \
                self._phis(seg_end - t)
            e0, e1, e2 = x0 - h0, x1 - h1, x2 - h2
            x0, v0 = h0 + a00 * e0 + a01 * v0, a10 * e0 + a11 * v0
            x1, v1 = h1 + b00 * e1 + b01 * v1, b10 * e1 + b11 * v1
            x2, v2 = h2 + c00 * e2 + c01 * v2, c10 * e2 + c11 * v2
            if play is not None:
                # the joint moves only when the horn pushes it (at the segment's end: within a
                # period the horn's motion is monotonic but for an overshoot's turn)
                p0 = min(max(p0, x0 - play[0]), x0 + play[0])
                p1 = min(max(p1, x1 - play[1]), x1 + play[1])
                p2 = min(max(p2, x2 - play[2]), x2 + play[2])
            t = seg_end
            k += 1
        if play is None:
            p0, p1, p2 = x0, x1, x2
        return (x0, x1, x2, v0, v1, v2, p0, p1, p2)

    def _phis(self, h: float) -> tuple:
        """The three joints' transitions over h seconds: a first-order joint's exactly, a
        second-order joint's from a cache (its closed form costs ~1 us; the segments repeat)."""
        tau0, tau1, tau2 = self._tau
        if self._any_second_order:
            so = self._second_order_phis(h)
        else:
            if tau0 == tau1 == tau2:                  # one first-order lag (the config's)
                phi = _lag_transition(h, tau0)
                return (phi, phi, phi)
            so = (None, None, None)
        return (so[0] or _lag_transition(h, tau0), so[1] or _lag_transition(h, tau1),
                so[2] or _lag_transition(h, tau2))

    def _second_order_phis(self, h: float) -> tuple:
        key = round(h, 7)
        phis = self._phi_cache.get(key)
        if phis is None:
            if len(self._phi_cache) > 64:
                self._phi_cache.clear()
            phis = self._phi_cache[key] = tuple(
                second_order_transition(wn, j.damping, h) if wn else None
                for wn, j in zip(self._wn, self.joints))
        return phis

    def _propagate_continuous(self, q: tuple, t: float, t_end: float) -> tuple:
        """Before the clock sync: the average activation delay and a first-order lag (the
        equivalent lag of a second-order response)."""
        cmds = self._cmds
        i = self._active_index(t)
        tau0, tau1, tau2 = self.equivalent_lags_s
        same_lag = tau0 > 0 and tau0 == tau1 == tau2
        cap = self.cap_s
        n_cmds = len(cmds)
        x0, x1, x2 = q[0], q[1], q[2]
        p0, p1, p2 = q[6], q[7], q[8]
        play = self._half_play
        while t < t_end:
            t_act, q_c, (b0, b1, b2), moving = cmds[i]      # (q_c: 3 angles, or the
            c0, c1, c2 = q_c[0], q_c[1], q_c[2]             # reset's 9-long state)
            t_next_cmd = cmds[i + 1][0] if i + 1 < n_cmds else math.inf
            ramp_end = t_act + cap
            ramping = moving and t < ramp_end
            seg_end = min(t_end, t_next_cmd, ramp_end) if ramping else min(t_end, t_next_cmd)
            h = seg_end - t
            m = min(t - t_act, cap)
            r0, r1, r2 = c0 + b0 * m, c1 + b1 * m, c2 + b2 * m   # target at the segment start
            if not ramping:
                b0 = b1 = b2 = 0.0
            # exact response of a first-order lag to r(t) = r0 + b (t - t_seg), b the target's
            # slope in the segment (the rate while ramping, else 0); per joint (_lag_step,
            # written out for one lag shared by the three: one exp instead of three, the same
            # operations)
            if same_lag:
                a = math.exp(-h / tau0)
                x0 = r0 + b0 * (h - tau0) + (x0 - r0 + b0 * tau0) * a
                x1 = r1 + b1 * (h - tau0) + (x1 - r1 + b1 * tau0) * a
                x2 = r2 + b2 * (h - tau0) + (x2 - r2 + b2 * tau0) * a
            else:
                x0 = _lag_step(x0, r0, b0, h, tau0)
                x1 = _lag_step(x1, r1, b1, h, tau1)
                x2 = _lag_step(x2, r2, b2, h, tau2)
            if play is not None:
                p0 = min(max(p0, x0 - play[0]), x0 + play[0])
                p1 = min(max(p1, x1 - play[1]), x1 + play[1])
                p2 = min(max(p2, x2 - play[2]), x2 + play[2])
            t = seg_end
            if t >= t_next_cmd:
                i += 1
        if play is None:
            p0, p1, p2 = x0, x1, x2
        return (x0, x1, x2, 0.0, 0.0, 0.0, p0, p1, p2)

    def advance_to(self, t_s: float) -> None:
        """Propagate the estimate to ``t_s`` and record it in the history (the per-frame
        call: :meth:`advance` without building the array)."""
        if t_s > self._t:
            self._q = self._propagate(self._q, self._t, t_s)
            self._t = float(t_s)
        self._samples.append((self._t, self._q))
        horizon = self._t - self._history_s
        while len(self._samples) > 2 and self._samples[1][0] <= horizon:
            self._samples.popleft()
        while len(self._cmds) > 1 and self._cmds[1][0] <= horizon:
            self._cmds.popleft()

    def at_floats(self, t_s: float) -> tuple:
        """:meth:`at` as a tuple of 3 floats (rad): the control law's per-frame query. A joint
        with its own delay (JointResponse.delay_s) is where its model was that much earlier."""
        if not self._delayed:
            return self._at_floats(t_s)
        d0, d1, d2 = self.joint_delays_s
        return (self._at_floats(t_s - d0)[0], self._at_floats(t_s - d1)[1],
                self._at_floats(t_s - d2)[2])

    def _at_floats(self, t_s: float) -> tuple:
        if t_s >= self._t:
            return self._propagate(self._q, self._t, t_s)[6:]
        for t_k, q_k in reversed(self._samples):
            if t_k <= t_s:
                return self._propagate(q_k, t_k, t_s)[6:]
        return self._samples[0][1][6:]

    def advance(self, t_s: float) -> np.ndarray:
        """Propagate the estimate to ``t_s`` and record it in the history."""
        self.advance_to(t_s)
        return np.array(self._q[6:])

    def at(self, t_s: float) -> np.ndarray:
        """Estimated joint angles at time ``t_s`` (past: from the recorded history)."""
        return np.array(self.at_floats(t_s))

    def predict(self, t_from_s: float, horizon_s: float) -> np.ndarray:
        """Joint angles at t_from + horizon with the setpoints sent so far (state unchanged)."""
        return self.at(t_from_s + horizon_s)
