"""The host's estimate of where the servos are (pure; no feedback exists on hobby servos).

The joint angles the control law uses for the Jacobian and the feed-forward come from the
setpoints sent: the firmware samples the latest setpoint once per servo period and the servo
follows with a first-order lag (docs/link.md). Angles in rad, rates in rad/s, times in s on
the controller clock.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

__all__ = ["ServoEstimate", "second_order_transition"]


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
        self.lag_s = float(lag_s)
        # a second-order response (natural frequency, damping) instead of the lag, when known
        # (a plant file from `gimbal-vbac identify`); with the period grid only
        self.set_response(natural_hz, damping)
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

    def set_response(self, natural_hz: float | None, damping: float = 0.75) -> None:
        """The servos' response: first-order with ``lag_s`` (natural_hz None), or second-order
        with this natural frequency (Hz) and damping ratio."""
        self.natural_hz = None if natural_hz is None else float(natural_hz)
        self.damping = float(damping)
        self._wn = 2.0 * math.pi * self.natural_hz if self.natural_hz else 0.0
        self._phi_cache: dict[float, tuple] = {}

    @property
    def equivalent_lag_s(self) -> float:
        """The response's small-signal lag (2 zeta / wn when second-order)."""
        return 2.0 * self.damping / self._wn if self.natural_hz else self.lag_s

    @property
    def period_grid(self) -> tuple[float, float] | None:
        """(host time of a firmware period end, period) when synchronised, else None."""
        return self._grid

    # The state is kept as tuples of 3 floats, not arrays: every propagated segment is a few
    # operations per joint, where numpy's per-call cost (1-3 us) is most of the work
    # (advance + at + command, a frame's use: 27 -> 15 us without the period grid, 20 -> 15
    # us with it, measured standalone). Arrays at the interface.

    def reset(self, q_rad: np.ndarray, t_s: float) -> None:
        # the state: 3 angles, then (second-order response) 3 rates
        q = tuple(np.asarray(q_rad, dtype=float).reshape(3).tolist()) + (0.0, 0.0, 0.0)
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
        (the reset's state has 6 entries in q)."""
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
        tau = self.lag_s
        k = math.floor((t - t0) / period + 1e-9)          # period start at or before t
        x0, x1, x2, v0, v1, v2 = q
        while t < t_end:
            t_p = t0 + k * period
            seg_end = min(t_end, t_p + period)
            h0, h1, h2 = self._held_target(t_p)
            h = seg_end - t
            if self._wn:
                # exact step of e'' = -wn^2 e - 2 zeta wn e', e = q - held (zero-order hold)
                p00, p01, p10, p11 = self._phi(h)
                e0, e1, e2 = x0 - h0, x1 - h1, x2 - h2
                x0, x1, x2 = h0 + p00 * e0 + p01 * v0, h1 + p00 * e1 + p01 * v1, \
                    h2 + p00 * e2 + p01 * v2
                v0, v1, v2 = p10 * e0 + p11 * v0, p10 * e1 + p11 * v1, p10 * e2 + p11 * v2
            elif tau > 0:
                a = math.exp(-h / tau)
                x0, x1, x2 = h0 + (x0 - h0) * a, h1 + (x1 - h1) * a, h2 + (x2 - h2) * a
                v0 = v1 = v2 = 0.0
            else:
                x0, x1, x2 = h0, h1, h2
                v0 = v1 = v2 = 0.0
            t = seg_end
            k += 1
        return (x0, x1, x2, v0, v1, v2)

    def _phi(self, h: float) -> tuple:
        key = round(h, 7)
        phi = self._phi_cache.get(key)
        if phi is None:
            if len(self._phi_cache) > 64:
                self._phi_cache.clear()
            phi = self._phi_cache[key] = second_order_transition(self._wn, self.damping, h)
        return phi

    def _propagate_continuous(self, q: tuple, t: float, t_end: float) -> tuple:
        """Before the clock sync: the average activation delay and a first-order lag (the
        equivalent lag of a second-order response)."""
        cmds = self._cmds
        i = self._active_index(t)
        tau = self.equivalent_lag_s
        cap = self.cap_s
        n_cmds = len(cmds)
        x0, x1, x2 = q[0], q[1], q[2]
        while t < t_end:
            t_act, q_c, (b0, b1, b2), moving = cmds[i]      # (q_c: 3 angles, or the
            c0, c1, c2 = q_c[0], q_c[1], q_c[2]             # reset's 6-long state)
            t_next_cmd = cmds[i + 1][0] if i + 1 < n_cmds else math.inf
            ramp_end = t_act + cap
            ramping = moving and t < ramp_end
            seg_end = min(t_end, t_next_cmd, ramp_end) if ramping else min(t_end, t_next_cmd)
            h = seg_end - t
            m = min(t - t_act, cap)
            r0, r1, r2 = c0 + b0 * m, c1 + b1 * m, c2 + b2 * m   # target at the segment start
            if tau > 0:
                # exact response of a first-order lag to r(t) = r0 + b (t - t_seg), b the
                # target's slope in the segment (the rate while ramping, else 0)
                a = math.exp(-h / tau)
                if ramping:
                    x0 = r0 + b0 * (h - tau) + (x0 - r0 + b0 * tau) * a
                    x1 = r1 + b1 * (h - tau) + (x1 - r1 + b1 * tau) * a
                    x2 = r2 + b2 * (h - tau) + (x2 - r2 + b2 * tau) * a
                else:
                    x0, x1, x2 = r0 + (x0 - r0) * a, r1 + (x1 - r1) * a, r2 + (x2 - r2) * a
            elif ramping:
                x0, x1, x2 = r0 + b0 * h, r1 + b1 * h, r2 + b2 * h
            else:
                x0, x1, x2 = r0, r1, r2
            t = seg_end
            if t >= t_next_cmd:
                i += 1
        return (x0, x1, x2, 0.0, 0.0, 0.0)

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
        """:meth:`at` as a tuple of 3 floats (rad): the control law's per-frame query."""
        if t_s >= self._t:
            return self._propagate(self._q, self._t, t_s)[:3]
        for t_k, q_k in reversed(self._samples):
            if t_k <= t_s:
                return self._propagate(q_k, t_k, t_s)[:3]
        return self._samples[0][1][:3]

    def advance(self, t_s: float) -> np.ndarray:
        """Propagate the estimate to ``t_s`` and record it in the history."""
        self.advance_to(t_s)
        return np.array(self._q[:3])

    def at(self, t_s: float) -> np.ndarray:
        """Estimated joint angles at time ``t_s`` (past: from the recorded history)."""
        return np.array(self.at_floats(t_s))

    def predict(self, t_from_s: float, horizon_s: float) -> np.ndarray:
        """Joint angles at t_from + horizon with the setpoints sent so far (state unchanged)."""
        return self.at(t_from_s + horizon_s)
