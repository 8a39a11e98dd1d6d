"""The sim report (JSON, ``sim --report``) and its human summary (docs/simulator.md).

Pure: the run's counters and ground truth in, a dict / text out.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config

__all__ = ["build_report", "summary_text", "injected_report", "guard_report"]


def build_report(cfg: Config, *, truth_summary: dict, t_first_lock_s, stats, frames_dropped_source: int,
                 setpoints_sent: int, final_state: str, sim_s: float | None = None,
                 stopped_by: str | None = None) -> dict[str, Any]:
    """The report's common fields: ground-truth pointing error after the first lock, loop
    rate, drops, faults, capture -> write latency. (The mode's fields come from the scenario.)

    ``duration_s`` is the simulated time actually run (``sim_s``; default the requested
    sim.duration_s), ``requested_duration_s`` what was asked, ``interrupted`` whether the run
    stopped early and ``stopped_by`` why (SIGINT, SIGTERM, stop command; null when complete)."""
    summary = truth_summary
    lat = np.asarray(stats.latencies_ms, float)
    profile = cfg.sim.profile
    return {
        "profile": profile if not profile.endswith(".csv") else Path(profile).name,
        "seed": cfg.sim.seed, "law": cfg.control.law,
        "duration_s": round(float(sim_s), 3) if sim_s is not None else cfg.sim.duration_s,
        "requested_duration_s": cfg.sim.duration_s,
        "interrupted": stopped_by is not None, "stopped_by": stopped_by,
        "realtime": cfg.sim.realtime,
        "rms_error_deg": summary["rms_error_deg"], "p95_error_deg": summary["p95_error_deg"],
        "max_error_deg": summary["max_error_deg"],
        "optical_axis_rms_deg": summary["optical_axis_rms_deg"],
        "roll_rms_deg": summary["roll_rms_deg"], "settle_time_s": summary["settle_time_s"],
        "settle_times_s": summary["settle_times_s"], "steps_unsettled": summary["steps_unsettled"],
        "t_first_lock_s": t_first_lock_s,
        "loop_hz": round(stats.loop_hz(), 3), "frames": stats.frames,
        "frames_dropped": stats.frames_dropped + frames_dropped_source,
        "reacquisitions": stats.reacquisitions, "faults": stats.faults,
        "camera_faults": stats.camera_faults, "link_faults": stats.link_faults,
        "latency_ms_mean": float(lat.mean()) if lat.size else None,
        "latency_ms_p95": float(np.percentile(lat, 95)) if lat.size else None,
        "setpoints_sent": setpoints_sent,
        # wall time of the event loop, also on the virtual clock (docs/performance.md)
        **_loop_stall(stats),
        "final_state": final_state,
        "mode": cfg.control.mode,
    }


def _loop_stall(stats) -> dict[str, Any]:
    health = getattr(stats, "loop_health", None)
    if health is None:
        return {"loop_stall_max_ms": None, "loop_stall_p99_ms": None}
    s = health.run_summary()
    return {"loop_stall_max_ms": s["loop_stall_max_ms"], "loop_stall_p99_ms": s["loop_stall_p99_ms"]}


def summary_text(r: dict, wall_s: float) -> str:
    """The lines `gimbal-vbac sim` prints."""
    def f(x, fmt="{:.3f}"):
        return "n/a" if x is None else fmt.format(x)
    speed = r["duration_s"] / wall_s if wall_s > 0 else float("nan")
    ran = f"{r['duration_s']:g} s"
    if r.get("interrupted"):
        ran = (f"{r['duration_s']:.2f} s of the {r.get('requested_duration_s', 0):g} s requested "
               f"(interrupted by {r.get('stopped_by') or 'a stop'})")
    return "\n".join([
        f"simulated {ran} of '{r['profile']}' (seed {r['seed']}, law {r['law']}) "
        f"in {wall_s:.1f} s wall ({speed:.1f}x real time)",
        f"pointing error after lock: RMS {f(r['rms_error_deg'])} deg, p95 {f(r['p95_error_deg'])}"
        f" deg, max {f(r['max_error_deg'])} deg (optical axis RMS {f(r['optical_axis_rms_deg'])},"
        f" roll RMS {f(r['roll_rms_deg'])})",
        f"loop {r['loop_hz']:.1f} Hz, {r['frames']} frames, {r['frames_dropped']} dropped, "
        f"latency mean {f(r['latency_ms_mean'], '{:.1f}')} ms, "
        f"{r['reacquisitions']} re-acquisitions, {r['faults']} faults, final state {r['final_state']}",
        f"event loop stall (wall time): max {f(r.get('loop_stall_max_ms'), '{:.1f}')} ms, "
        f"p99 {f(r.get('loop_stall_p99_ms'), '{:.1f}')} ms",
        *_mode_summary(r),
    ])


# The report keys each mode's summary line shows.
_MODE_SUMMARY_KEYS = {
    "slew": ("slew_time_s", "planned_time_s", "final_error_deg", "final_rms_deg",
             "overshoot_deg", "slew_phase"),
    "dct": ("final_error_deg", "iterations_to_tolerance", "rms_after_convergence_deg",
            "dct_converged", "dct_lost_s"),
    "centre": ("centre_error_px_rms", "roll_rms_deg"),
    "hold": ("held_rms_deg",),
    "follow": ("follow_lag_s", "follow_delay_s", "follow_jerk", "hand_jerk",
               "follow_edge_step_deg", "held_rms_deg"),
}


def _mode_summary(r: dict) -> list[str]:
    keys = _MODE_SUMMARY_KEYS.get(r.get("mode"), ())
    if "initial_offset_deg" in r and "final_error_deg" not in keys:
        keys = keys + ("final_error_deg",)
    if not keys:
        return []
    def cell(k):
        v = r.get(k)
        if isinstance(v, float):
            return f"{k} {v:.4g}"
        if isinstance(v, dict):           # per axis (follow)
            return f"{k} {{" + ", ".join(f"{a}: {x:.4g}" if isinstance(x, float) else f"{a}: {x}"
                                         for a, x in v.items()) + "}"
        return f"{k} {v}"
    lines = [f"mode {r['mode']}: " + ", ".join(cell(k) for k in keys)]
    if r.get("dct_reason"):
        lines.append(f"mode dct: {r['dct_reason']}")
    return lines


# How long after a fault's end the pointing error must be back under its target (issue 14).
SETTLE_AFTER_RECOVERY_S = 3.0


def injected_report(injected, state_log, events, t_err, err_deg, t_q, q_rad,
                    t_end: float) -> list[dict[str, Any]]:
    """Per injected fault (kind, t_s, dur_s): when the controller noticed it (a FAULT entry
    or a dropped stale frame after t_s), when it was back in HOLD after the fault's end, the
    largest true pointing error from SETTLE_AFTER_RECOVERY_S after that to the next fault (or
    the end), and the fastest true joint motion from the fault's end to that point (deg/s).
    None where the controller did not notice, or did not recover."""
    out = []
    starts = sorted(t for _, t, _ in injected)
    for kind, t0, dur in injected:
        t1 = t0 + dur
        # (a stalled host can notice only once it runs again: from the stall's end)
        t_from = t1 if kind == "host-stall" else t0
        noticed = [t for t, st, _ in state_log if st == "FAULT" and t >= t0] + \
                  [t for t, ev, _ in events if ev == "stale_frame" and t >= t0]
        t_det = min(noticed) if noticed else None
        nxt = min([t for t in starts if t > t0] + [t_end])
        # back in HOLD: the first HOLD after the fault's end and after any state the fault
        # caused (a fault dealt with in place, without leaving HOLD, recovers at its end)
        left = [t for t, st, _ in state_log if st != "HOLD" and t0 <= t < nxt]
        t_from_rec = max([t1] + left)
        back = [t for t, st, _ in state_log if st == "HOLD" and t >= t_from_rec]
        state_then = [st for t, st, _ in state_log if t <= t_from_rec]
        t_rec = t1 if not left and state_then and state_then[-1] == "HOLD" else \
            (min(back) if back else None)
        max_err = max_speed = None
        if t_rec is not None:
            w = (t_err >= t_rec + SETTLE_AFTER_RECOVERY_S) & (t_err < nxt)
            max_err = float(err_deg[w].max()) if w.any() else None
            m = (t_q >= t1) & (t_q <= min(t_rec + SETTLE_AFTER_RECOVERY_S, nxt))
            if m.sum() >= 2:
                dq = np.abs(np.diff(q_rad[m], axis=0)) / np.diff(t_q[m])[:, None]
                max_speed = float(np.degrees(dq.max()))
        out.append({"kind": kind, "t_s": t0, "dur_s": dur,
                    "detected_after_s": None if t_det is None else round(max(t_det - t_from, 0.0), 4),
                    "recovered_after_s": None if t_rec is None else round(t_rec - t1, 4),
                    "max_error_deg_after": max_err, "max_joint_speed_deg_s_after": max_speed})
    return out


def guard_report(law) -> dict[str, Any]:
    """The feed-forward law's guard and timing estimate (zero / None for the other laws)."""
    events = list(getattr(law, "guard_events", ()))
    est = getattr(law, "estimator", None)
    return {
        "guard_events": len(events),
        "guard_log": [{"t_s": round(t, 3), "from": a, "to": b, "why": why}
                      for t, a, b, why in events],
        "law_level": getattr(law, "level_name", None),
        "estimated_camera_latency_ms": None if est is None else round(est.latency_s * 1e3, 2),
        "estimated_servo_lag_ms": None if est is None else round(est.lag_s * 1e3, 2),
        "estimated_servo_natural_hz": None if est is None or est.natural_hz is None
        else round(est.natural_hz, 2),
        # the learned predictor of the hand (control/hand_predictor.py): the share of the
        # full level's frames (with it ready) in which each joint used it; None: off
        "hand_predictor_used": None if getattr(law, "hand", None) is None
        else [round(n / law.hand_frames, 3) if law.hand_frames else 0.0
              for n in law.hand_used],
        # ... and how often its regressor restarted (gaps in the frames, bad samples)
        "hand_predictor_restarts": None if getattr(law, "hand", None) is None
        else law.hand.restarts,
    }
